"""The compiled CPU backend of the solver: one Levenberg–Marquardt loop per sample (numba).

The torch solver (:mod:`torchcont.solver`) runs every LM iteration as a few hundred batched
tensor operations. On a CPU that has two costs the arithmetic does not explain: a fixed dispatch
cost per operation (most of an iteration at small batches: a single target, the stalled tail of a
large batch, an RL env's retries), and at large batches the (B, n, 3, 3) tensors streamed through
memory once per operation. This package runs the same algorithm sample by sample, with all of one
sample's data in a few kilobytes and the samples spread over the CPU's threads; each sample
converges on its own (no active set, no tail). The iterates are the torch loop's up to rounding
(tests/test_compiled.py compares residuals, Jacobians, steps, whole solves and the contact loop).

Modules, by the solver's concepts: :mod:`.elements` (element terms; the scalar Hessian is generated
by :mod:`._codegen`), :mod:`.assembly` (node residual and Jacobian blocks, backbone sums),
:mod:`.steps` (the LM steps), :mod:`.lm` (the LM loop), :mod:`.geometry` (cylinder distances,
closest points, contact candidates), :mod:`.contact` (Table 2's loop), :mod:`.descent` (the energy
descents in contact), :mod:`.layout` (status codes and settings by name) and :mod:`.bridge` (the
only module the solver calls).

The first call compiles the kernels (about 80 s on two cores; the contact loop, the active-set finish and
the energy descent about 70, 50 and 45 s more at their first use); numba caches them on disk (:mod:`.jit`),
so later processes load them in about a second.
"""
