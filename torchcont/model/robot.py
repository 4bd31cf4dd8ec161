"""Robot parameters (Table 3 of the paper).

Units throughout torchcont: lengths in mm, forces in N, moduli in MPa (= N/mm²),
stiffnesses in N·mm², moments in N·mm, curvatures in 1/mm.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


def unit(values: tuple[float, ...]) -> tuple[tuple[float, ...], float]:
    """(values / ‖values‖, ‖values‖) of finite numbers, without overflow or underflow.

    The components are divided by the largest magnitude before the norm is taken, so that
    (1e200, 1e200, 0) gives (0.707…, 0.707…, 0) rather than 1e400 = inf and a zero vector. The
    norm returned may be inf (it is only compared with a threshold); the unit vector is finite.
    All zero: (values, 0.0).
    """
    m = max(abs(v) for v in values)
    if m == 0:
        return tuple(values), 0.0
    scaled = [v / m for v in values]
    s = math.sqrt(sum(v * v for v in scaled))  # in [1, √len]
    return tuple(v / s for v in scaled), m * s


@dataclasses.dataclass(frozen=True)
class Robot:
    """Parameters of a continuum robot with an elastic backbone.

    Attributes:
        length: backbone length L, mm.
        diameter: outer robot diameter d, mm (inflates obstacles, seed note 5).
        rod_diameter: elastic backbone diameter d_e, mm.
        young_modulus: E, MPa.
        shear_modulus: G, MPa.
        weight_per_length: weight per unit length f_g, N/mm (0 for a weightless rod).
        n_sections: number of actuated sections m (airbag sections).
        bending_stiffness: EI, N·mm². Derived as E·π·d_e⁴/64 (Eq. 10) when ``None``.
        torsional_stiffness: GJ, N·mm². Derived as G·π·d_e⁴/32 (Eq. 10) when ``None``.
        base_position: position of the clamped base node, mm, world frame.
        base_quaternion: orientation of the clamped base (scalar first, q1..q4 of the paper);
            the backbone tangent is the third column of R(q) (Eq. 2). The default (0, 1, 0, 0)
            is a rotation by π about x: the robot hangs along −z (seed note 7).
        gravity: unit direction of gravity, world frame (default −z).

    Example:
        >>> import dataclasses, torchcont as tc
        >>> robot = tc.Robot.paper()
        >>> round(robot.EI, 2)
        11.89
        >>> stiff = dataclasses.replace(robot, bending_stiffness=1e4)
        >>> stiff.EI
        10000.0
    """

    length: float = 1000.0
    diameter: float = 40.0
    rod_diameter: float = 2.5
    young_modulus: float = 6.2
    shear_modulus: float = 2.4
    weight_per_length: float = 0.004
    n_sections: int = 10
    bending_stiffness: float | None = None
    torsional_stiffness: float | None = None
    base_position: Vec3 = (0.0, 0.0, 0.0)
    base_quaternion: Quat = (0.0, 1.0, 0.0, 0.0)
    gravity: Vec3 = (0.0, 0.0, -1.0)

    def __post_init__(self) -> None:
        def positive(name: str, value: float, allow_zero: bool = False) -> None:
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValueError(f"Robot.{name} must be a finite number, got {value!r}")
            if value < 0 or (value == 0 and not allow_zero):
                raise ValueError(f"Robot.{name} must be {'≥' if allow_zero else '>'} 0, got {value!r}")
            object.__setattr__(self, name, float(value))  # numpy scalars become plain floats

        positive("length", self.length)
        positive("diameter", self.diameter, allow_zero=True)
        positive("rod_diameter", self.rod_diameter)
        positive("young_modulus", self.young_modulus)
        positive("shear_modulus", self.shear_modulus)
        positive("weight_per_length", self.weight_per_length, allow_zero=True)
        count = self.n_sections
        if isinstance(count, bool) or not isinstance(count, numbers.Integral) or count < 1:
            raise ValueError(f"Robot.n_sections must be a positive int, got {self.n_sections!r}")
        object.__setattr__(self, "n_sections", int(self.n_sections))
        if self.bending_stiffness is not None:
            positive("bending_stiffness", self.bending_stiffness)
        if self.torsional_stiffness is not None:
            positive("torsional_stiffness", self.torsional_stiffness)
        for name, size in (("base_position", 3), ("base_quaternion", 4), ("gravity", 3)):
            try:
                value = tuple(float(v) for v in getattr(self, name))
            except (TypeError, ValueError):
                raise ValueError(f"Robot.{name} must be {size} finite numbers, got {getattr(self, name)!r}") from None
            if len(value) != size or not all(math.isfinite(v) for v in value):
                raise ValueError(f"Robot.{name} must be {size} finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        q, qn = unit(self.base_quaternion)
        if qn < 1e-12:
            raise ValueError(f"Robot.base_quaternion must be non-zero, got {self.base_quaternion!r}")
        object.__setattr__(self, "base_quaternion", q)
        g, gn = unit(self.gravity)
        if gn < 1e-12:
            raise ValueError(
                f"Robot.gravity must be a non-zero direction (use weight_per_length=0 for none), got {self.gravity!r}"
            )
        object.__setattr__(self, "gravity", g)
        self._check_scales()

    def _check_scales(self) -> None:
        """The solver's scales (L², L³, EI, GJ, the reference force EI/L² + f_g·L and the loads in its
        units) must be normal floats, or valid fields would overflow or divide by zero inside a solve."""
        L, EI, GJ, w = self.length, self.EI, self.GJ, self.weight_per_length
        scales = {
            "L²": lambda: L * L,
            "L³": lambda: L**3,
            "EI": lambda: EI,
            "GJ": lambda: GJ,
            "EI/L²": lambda: EI / (L * L),
            "GJ/EI": lambda: GJ / EI,
            "d/L": lambda: max(self.diameter, self.rod_diameter) / L,
            "f_g·L³/EI": lambda: w * L**3 / EI,
        }
        small_ok = {"f_g·L³/EI"}  # a negligible weight is as good as none
        for name, scale in scales.items():
            try:
                value = scale()
            except (OverflowError, ZeroDivisionError):
                value = math.inf
            if not (math.isfinite(value) and (1e-200 <= value or name in small_ok) and value <= 1e200):
                raise ValueError(
                    f"Robot parameters out of range: {name} = {value:.3g}, the solver needs its scales in "
                    f"1e-200..1e200 (length={L!r}, rod_diameter={self.rod_diameter!r}, EI={EI!r}, GJ={GJ!r})"
                )

    @classmethod
    def paper(cls) -> Robot:
        """The prototype of Table 3: L = 1000 mm, d = 40 mm, d_e = 2.5 mm, E = 6.2 MPa,
        G = 2.4 MPa, f_g = 0.004 N/mm, 10 sections, hanging along −z."""
        return cls()

    @property
    def EI(self) -> float:
        """Bending stiffness k_x = k_y, N·mm² (Eq. 10)."""
        if self.bending_stiffness is not None:
            return float(self.bending_stiffness)
        return self.young_modulus * math.pi * self.rod_diameter**4 / 64.0

    @property
    def GJ(self) -> float:
        """Torsional stiffness k_z, N·mm² (Eq. 10)."""
        if self.torsional_stiffness is not None:
            return float(self.torsional_stiffness)
        return self.shear_modulus * math.pi * self.rod_diameter**4 / 32.0

    @property
    def radius(self) -> float:
        """Outer radius d/2, mm."""
        return self.diameter / 2.0

    def to_dict(self) -> dict:
        """Plain-dict form (for JSON metadata), with the derived stiffnesses filled in."""
        out = dataclasses.asdict(self)
        out["bending_stiffness"] = self.EI
        out["torsional_stiffness"] = self.GJ
        return out
