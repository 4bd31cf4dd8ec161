"""The solver's settings: :class:`LMConfig` (Table 1, the algorithm only) and :class:`ContactConfig` (Table 2).

Which loops run them (torch or compiled) and how batches are split are keywords of the entry
points (:func:`torchcont.solve`), not settings here.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np
import torch

_CONTACT_BOOL_FIELDS = ("marquardt", "cold_restart", "damping_retry", "resume", "finish_first", "descent")
_CONTACT_INT_FIELDS = (
    "max_outer", "inner_max_iterations", "stall_iterations", "frozen_stall_iterations", "finish_iterations",
    "finish_after",
)  # fmt: skip
CONTACT_METHODS = ("active_set", "table2")


@dataclasses.dataclass(frozen=True)
class ContactConfig:
    """Parameters of the contact loop (Table 2).

    Attributes:
        rho: initial penalty ρ (Table 2: 2), in units of F_ref/L (F_ref = EI/L² + wL).
        multiplier: initial multiplier λ⁽⁰⁾ (Table 2: 0), units of F_ref.
        max_outer: outer iterations K (Table 2: 10).
        rho_growth: factor on ρ when a sample's violation fell by less than 1/``rho_progress`` in an
            outer iteration (1: Table 2's fixed ρ).
        rho_progress: the violation must fall to this share of its previous value in an outer
            iteration, or ρ grows (0.25: by 4×).
        rho_max: upper bound of ρ.
        penetration_tol: largest accepted penetration of any node or segment, mm.
        gap_tol: largest accepted gap under a contact that carries force, mm (both 0.01 mm, issue
            #3's acceptance level; docs/model.md, History).
        band: candidates closer to an obstacle than this (mm) get a contact slot in the next
            solve, so that the backbone can slide into contact within one solve (5 mm converges as
            well as 25 mm, with fewer slots).
        stall_tol: an inner solve that stalls below this scaled residual (float64; the LM
            tolerance in float32) counts as converged (see :func:`solve_contact`).
        warm_rho: initial ρ when a solve is warm-started from a previous contact solution (its
            multipliers are close already, so the soft start of Table 2 is not needed).
            ``init="learned"`` carries no multipliers: its loop starts from the free solution at ``rho``.
        inner_max_iterations: LM iterations per inner solve (the next outer iteration goes on
            from where it stopped, with new planes).
        marquardt: scale the LM damping of the inner solves by diag(JᵀJ): the contact forces and
            the rotations have very different scales, and with Table 1's μI damping the inner
            solves of the paper robot stall near 1e-6.
        stall_iterations: stall test of the inner solves (at least ``LMConfig.stall_iterations``).
        frozen_stall_iterations: stall test of the re-solve with frozen branches after an inner
            solve stalled (at most ``stall_iterations``): the re-solve starts where the stall left
            off and either converges within a few iterations or not at all.
        cold_restart: a sample whose warm contact start (``init=`` a contact Solution) does not
            converge is solved again cold (free solve, then the loop). False: it keeps its failed
            status instead, e.g. where the caller needs the backbone to stay on its side of an
            obstacle (a cold solve may converge on the other side).
        force_tol: largest accepted force, in units of F_ref, where the answer has none: a pulling
            (negative) force unknown of the inner solve, or a force unknown of a contact that the
            augmented Lagrangian leaves free (max(0, λ − ρc) = 0). The contact rows are scaled by
            1/ρ and pin those unknowns only to ρ × the residual: without this test a large ρ lets
            them hold forces across gaps of millimetres (docs/model.md). In float32 at least
            ``FORCE_TOL_FLOAT32`` (1e-3; see :func:`torchcont.solver.contact.effective_force_tol`).
        resume: a sample that fails is first solved once more from where its loop stopped (its
            shape and multipliers, as a warm start at ``warm_rho``, without a cold restart): another
            ``max_outer`` outer iterations for the samples whose contact points are still sliding
            into place. False skips it. Neither retry runs where the energy descent follows (a
            float64 inverse solve with ``descent`` and ``LMConfig.continuation``): the ray
            continuation and the descent convert the same samples at less CPU time (docs/model.md);
            in float32 the resume brings first-loop failures to the float64 answer, so both run.
        damping_retry: a sample that still fails is solved once more with Table 1's μI damping in
            the inner solves (``marquardt`` off; see docs/model.md, Retry). False skips it, e.g.
            under a small iteration budget where it does not pay (the RL envs' step budget). As
            ``resume``, not where the energy descent follows.
        method: "active_set" (the default; :mod:`torchcont.solver.active_set`: the contact set's equality rows,
            updated by the sign of the forces and the penetrating candidates, from a previous
            contact solution at once or after ``finish_after`` outer iterations of Table 2's loop;
            the loop takes over where it fails) or "table2" (Table 2's augmented-Lagrangian loop alone,
            :mod:`torchcont.solver.contact`; Experiment 3 of the reproduction). The forward model runs
            Table 2's loop with either method, and the finish for the samples the loop leaves unconverged.
        finish_iterations: solves of the active-set finish before a sample goes on with Table 2.
        finish_after: Table 2's outer iterations before the finish on a cold start (at most
            ``max_outer``; a sample the finish leaves goes on with the loop's remaining ones). 4:
            the loop's late outer iterations gain ≈ 0.7× per iteration, which the finish saves
            (docs/model.md, "Cold starts of the active-set method").
        finish_rho: ρ of the finish's proximal rows (f − λ)/ρ + c = 0, units of F_ref/L.
        finish_first: "active_set" from a previous contact solution runs the finish first (Table 2's
            loop where it fails). False: Table 2's warm start first and the finish as the polish of
            what it converges in contact, for starts that the finish has just failed from (the resume
            retry, :func:`torchcont.solver.fallbacks.contact_retries`; docs/model.md).
        descent: inverse solves with obstacles whose answer is a saddle or whose contact solve
            fails after every other fallback run the inverse energy descent in contact
            (:func:`torchcont.solver.descent.inverse_descent`, the tip held) and keep the stable
            answer it leads to: more targets CONVERGED, at ~2–10 ms of one CPU thread per such
            sample and start (docs/model.md, "The failing tail"). It replaces the contact retries
            (``resume``, ``damping_retry``) of inverse solves. False: the UNSTABLE or failed status
            stays (the RL envs' step budget and Experiment 3 turn it off).
    """

    rho: float = 2.0
    multiplier: float = 0.0
    max_outer: int = 10
    rho_growth: float = 100.0
    rho_progress: float = 0.25
    rho_max: float = 1e9
    penetration_tol: float = 1e-2
    gap_tol: float = 1e-2
    band: float = 5.0
    stall_tol: float = 1e-7
    warm_rho: float = 200.0
    inner_max_iterations: int = 100
    marquardt: bool = True
    stall_iterations: int = 8
    frozen_stall_iterations: int = 3
    cold_restart: bool = True
    damping_retry: bool = True
    force_tol: float = 1e-6
    resume: bool = True
    method: str = "active_set"
    finish_iterations: int = 8
    finish_after: int = 4
    finish_rho: float = 1e4
    finish_first: bool = True
    descent: bool = True

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            name, value = f.name, getattr(self, f.name)
            is_bool = isinstance(value, (bool, np.bool_))
            if name == "method":
                if not isinstance(value, str) or value not in CONTACT_METHODS:
                    raise ValueError(f"ContactConfig: method must be one of {CONTACT_METHODS}, got {value!r}")
            elif name in _CONTACT_BOOL_FIELDS:
                if not is_bool:
                    raise TypeError(f"ContactConfig: {name} must be a bool, got {value!r}")
                object.__setattr__(self, name, bool(value))
            elif name in _CONTACT_INT_FIELDS:
                if is_bool or not isinstance(value, numbers.Integral):
                    raise TypeError(f"ContactConfig: {name} must be an integer, got {value!r}")
                object.__setattr__(self, name, int(value))
            else:
                if is_bool or not isinstance(value, numbers.Real):
                    raise TypeError(f"ContactConfig: {name} must be a real number, got {value!r}")
                if not math.isfinite(value):
                    raise ValueError(f"ContactConfig: {name} must be finite, got {value!r}")
                object.__setattr__(self, name, float(value))
        c = self
        checks = (
            (c.rho > 0, f"rho must be > 0, got {c.rho!r}"),
            (c.multiplier >= 0, f"multiplier must be ≥ 0, got {c.multiplier!r}"),
            (c.max_outer >= 1, f"max_outer must be ≥ 1, got {c.max_outer!r}"),
            (c.rho_growth >= 1, f"rho_growth must be ≥ 1, got {c.rho_growth!r}"),
            (0 < c.rho_progress <= 1, f"rho_progress must be in (0, 1], got {c.rho_progress!r}"),
            (c.rho_max >= c.rho, f"rho_max must be ≥ rho, got rho_max={c.rho_max!r}, rho={c.rho!r}"),
            (0 < c.warm_rho <= c.rho_max, f"warm_rho must be in (0, rho_max], got {c.warm_rho!r}"),
            (c.penetration_tol > 0, f"penetration_tol must be > 0, got {c.penetration_tol!r}"),
            (c.gap_tol > 0, f"gap_tol must be > 0, got {c.gap_tol!r}"),
            (c.force_tol > 0, f"force_tol must be > 0, got {c.force_tol!r}"),
            (c.band >= 0, f"band must be ≥ 0, got {c.band!r}"),
            (0 <= c.stall_tol < 1, f"stall_tol must be in [0, 1), got {c.stall_tol!r}"),
            (c.inner_max_iterations >= 1, f"inner_max_iterations must be ≥ 1, got {c.inner_max_iterations!r}"),
            (c.stall_iterations >= 1, f"stall_iterations must be ≥ 1, got {c.stall_iterations!r}"),
            (c.frozen_stall_iterations >= 1, f"frozen_stall_iterations must be ≥ 1, got {c.frozen_stall_iterations!r}"),
            (c.finish_iterations >= 1, f"finish_iterations must be ≥ 1, got {c.finish_iterations!r}"),
            (c.finish_after >= 1, f"finish_after must be ≥ 1, got {c.finish_after!r}"),
            (c.finish_rho > 0, f"finish_rho must be > 0, got {c.finish_rho!r}"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"ContactConfig: {msg}")


# LMConfig's fields that hold counts and switches; the others (but ``contact``) are real numbers.
_INT_FIELDS = frozenset({"max_iterations", "max_backtracks", "stall_iterations", "continuation"})
_BOOL_FIELDS = frozenset({"marquardt"})


@dataclasses.dataclass(frozen=True)
class LMConfig:
    """Levenberg–Marquardt parameters. β, w and the σ thresholds default to Table 1.

    Three defaults depart from Table 1, all measured (benchmarks/RESULTS.md): the damping is
    λ = μ·‖f‖ instead of μ, and μ⁽⁰⁾ = 1e-4 instead of 0.1 (fewer iterations and more converged
    samples for both the heavy paper robot and stiff validation rods); the Armijo constant is
    α = 0.01 instead of 0.4 (Table 1's α rejects about 70 % of the full steps from the straight
    start: 1.2–1.4× less time there, more samples converged, the default start unchanged).
    ``LMConfig.table1()`` gives the paper's settings exactly.

    Attributes:
        alpha: Armijo constant α (Table 1: 0.4).
        beta: backtracking factor β.
        mu: initial damping μ⁽⁰⁾ (Table 1: 0.1).
        mu_warm: μ⁽⁰⁾ of the free solves that :func:`torchcont.solve` starts from a previous
            :class:`~torchcont.Solution` (a converged neighbour, e.g. the last step of a path) or
            from ``init="learned"`` (the network's shape and tip force, 0.3 mm median tip error),
            where ``mu`` damps too long: the soft bending and torsion directions of the heavy
            paper robot have eigenvalues of JᵀJ near 1e-11 (scaled), and λ = μ‖f‖ stays above
            them for several iterations, so the last digits converge linearly (docs/model.md,
            History). The contact loop and :func:`torchcont.equilibrium` keep ``mu``. ``None``:
            ``mu``.
        w: damping factor w.
        sigma_low, sigma_high: ratio thresholds: μ·w below, μ/w above.
        damping_power: δ in λ = μ·‖f‖^δ (1: Fan–Yuan; 0: Table 1 as printed).
        marquardt: scale the damping by diag(JᵀJ) instead of Table 1's μI.
        tol: convergence threshold on ‖f‖∞ of the scaled residual (forces in F_ref = EI/L² + wL,
            lengths in L). ``None``: 1e-11 in float64 (tip error ~1e-8 mm for a 1 m robot), 2e-5
            in float32.
        max_iterations: LM iterations per sample and solve stage.
        max_backtracks: Armijo reductions before a step is rejected.
        stall_iterations: iterations without halving ‖f‖∞ before a sample is STALLED.
        mu_min, mu_max: bounds of μ; reaching mu_max means the sample DIVERGED.
        continuation: number of stages of the fallback for samples that stall or run out of
            iterations: along the target's ray for :func:`torchcont.solve` (also, warm-started in
            contact, for obstacle solves that still fail after the contact retries), a load ramp
            for :func:`torchcont.equilibrium`; 0 disables it (and, for :func:`torchcont.solve`, the
            patient restart of samples that still stall, :func:`torchcont.solver.fallbacks.patient_restart`).

    Raises:
        TypeError: a field of the wrong type (a float or bool where an integer is meant, a
            non-bool switch, a ``contact`` that is not a :class:`ContactConfig`).
        ValueError: a value out of its range, NaN/inf, or ``mu``/``mu_warm`` ≥ ``mu_max``.
    """

    alpha: float = 0.01
    beta: float = 0.55
    mu: float = 1e-4
    mu_warm: float | None = 1e-8
    w: float = 2.0
    sigma_low: float = 0.45
    sigma_high: float = 0.75
    damping_power: float = 1.0
    marquardt: bool = False
    tol: float | None = None
    max_iterations: int = 100
    max_backtracks: int = 20
    stall_iterations: int = 8
    mu_min: float = 1e-12
    mu_max: float = 1e12
    continuation: int = 4
    contact: ContactConfig = ContactConfig()

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            name, value = f.name, getattr(self, f.name)
            if name == "contact":
                if not isinstance(value, ContactConfig):
                    raise TypeError(f"LMConfig: contact must be a ContactConfig, got {type(value).__name__}")
            elif name in _BOOL_FIELDS:
                if not isinstance(value, (bool, np.bool_)):
                    raise TypeError(f"LMConfig: {name} must be a bool, got {value!r}")
                object.__setattr__(self, name, bool(value))
            elif name in _INT_FIELDS:
                if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
                    raise TypeError(f"LMConfig: {name} must be an integer, got {value!r}")
                object.__setattr__(self, name, int(value))
            elif value is None and name in ("mu_warm", "tol"):
                pass
            else:
                if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
                    none = " or None" if name in ("mu_warm", "tol") else ""
                    raise TypeError(f"LMConfig: {name} must be a real number{none}, got {value!r}")
                if not math.isfinite(value):
                    raise ValueError(f"LMConfig: {name} must be finite, got {value!r}")
                object.__setattr__(self, name, float(value))
        checks = (
            (0 < self.alpha < 1, f"alpha must be in (0, 1), got {self.alpha!r}"),
            (0 < self.beta < 1, f"beta must be in (0, 1), got {self.beta!r}"),
            (self.mu > 0, f"mu must be > 0, got {self.mu!r}"),
            (self.mu_warm is None or self.mu_warm > 0, f"mu_warm must be > 0 or None, got {self.mu_warm!r}"),
            (self.w > 1, f"w must be > 1, got {self.w!r}"),
            (
                0 <= self.sigma_low <= self.sigma_high,
                f"need 0 ≤ sigma_low ≤ sigma_high, got sigma_low={self.sigma_low!r}, sigma_high={self.sigma_high!r}",
            ),
            (self.damping_power >= 0, f"damping_power must be ≥ 0, got {self.damping_power!r}"),
            (self.tol is None or self.tol > 0, f"tol must be > 0 or None, got {self.tol!r}"),
            (self.max_iterations >= 0, f"max_iterations must be ≥ 0, got {self.max_iterations!r}"),
            (self.max_backtracks >= 0, f"max_backtracks must be ≥ 0, got {self.max_backtracks!r}"),
            (self.stall_iterations >= 1, f"stall_iterations must be ≥ 1, got {self.stall_iterations!r}"),
            (
                0 < self.mu_min < self.mu_max,
                f"need 0 < mu_min < mu_max, got mu_min={self.mu_min!r}, mu_max={self.mu_max!r}",
            ),
            # μ ≥ mu_max is the divergence test: a start there would mark every sample DIVERGED
            (self.mu < self.mu_max, f"mu must be < mu_max, got mu={self.mu!r}, mu_max={self.mu_max!r}"),
            (
                self.mu_warm is None or self.mu_warm < self.mu_max,
                f"mu_warm must be < mu_max, got mu_warm={self.mu_warm!r}, mu_max={self.mu_max!r}",
            ),
            (self.continuation >= 0, f"continuation must be ≥ 0, got {self.continuation!r}"),
        )
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"LMConfig: {msg}")

    @classmethod
    def table1(cls, **overrides) -> LMConfig:
        """Table 1 exactly: α = 0.4, λ = μ (no ‖f‖ factor), μ⁽⁰⁾ = 0.1, μI damping, no stall test, no fallback."""
        kw = dict(
            alpha=0.4, mu=0.1, mu_warm=None, damping_power=0.0, marquardt=False, continuation=0, stall_iterations=10**9
        )
        kw.update(overrides)
        return cls(**kw)

    def for_warm_start(self) -> LMConfig:
        """This config for a solve started near the answer (a previous Solution, ``init="learned"``):
        μ⁽⁰⁾ = ``mu_warm``."""
        return self if self.mu_warm is None else dataclasses.replace(self, mu=self.mu_warm)

    def tolerance(self, dtype: torch.dtype) -> float:
        if self.tol is not None:
            return self.tol
        return 1e-11 if dtype == torch.float64 else 2e-5
