"""The solver: residuals, banded LM steps, the LM loop (Table 1), the contact loop (Table 2), the
fallbacks, and the entry points :func:`~torchcont.solve` and :func:`~torchcont.equilibrium`."""
