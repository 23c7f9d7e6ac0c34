"""Frequency-domain analysis of the closed loop.

- `linearize`: the exact discrete-time linearisation of the simulator's own step
  (`fsmc.rollout.step.Loop.step`, by `jax.jacfwd`) about an operating point, as a
  `LinearModel` (A, B, C, D, dt and named inputs/outputs; ``.to_control()`` exports it to
  python-control), for a machine of any n axes (n from the plant; coordinate and axis
  names from `coordinate_names` and `axis_names`, or given);
- on a model (`fsmc.analysis.frequency`): `poles`, `frequency_response`, `transfer`,
  `reference_response`, `response_at` (one frequency, from the matrices), the
  per-coordinate (per-axis) `sensitivity`, `complementary_sensitivity`, `loop_gain`,
  `disturbance_to_error`, `noise_to_force`, `estimate_response` ((..., n_f, n) arrays), and
  `loop_report` (gain and phase margins, peak sensitivity, bandwidth), `white_noise_rms`;
- criteria of a gain set for tuning (`fsmc.analysis.criteria`): `peak_sensitivity`,
  `gain_margin`, `phase_margin`, `bandwidth`, `max_pole_real`, each
  ``(plant, gains, controller) -> scalar``;
- robustness of the multivariable loop at the plant input (`fsmc.analysis.robustness`):
  `disk_margins` (loop-at-a-time and multiloop, with skew), `sigma_peaks` (of S and T),
  `delay_margin` (seconds and samples), `worst_case` over a batch of plants;
- transparency of a bilateral pair (`fsmc.analysis.transparency`): `hybrid_matrix`
  (Hannaford's H, ideal ``[[0, 1], [-1, 0]]``), `transparency` (its deviation and band) and
  the criterion `hybrid_deviation` (its largest deviation over a band, for tuning), and
  `pair_stable` (no pole beyond the unit circle but the free common mode's two at z = 1);
- comparisons of controllers and gain sets (`fsmc.analysis.compare`).

Everything is JAX: differentiable in the gains, jit-able, and batched over gain sets
(``jax.vmap(lambda g: linearize(plant, g, ctrl))(many)`` gives a batch of models that every
function maps over). Use float64. Layer: imports `fsmc.model` and `fsmc.rollout` only.

Example:
    >>> jax.config.update("jax_enable_x64", True)
    >>> ctrl = fsmc.Controller(estimator="dob_function", ideal_sensor=True)
    >>> model = fsmc.linearize(fsmc.paper_plant(), fsmc.paper_gains(), controller=ctrl)
    >>> fsmc.analysis.poles(model).s                           # rad/s
    >>> fsmc.analysis.loop_report(model).pm                    # deg, per coordinate
    >>> fsmc.analysis.sensitivity(model, [1.0, 10.0, 100.0])  # S per coordinate, at Hz
"""

from fsmc.analysis import compare
from fsmc.analysis.criteria import (
    bandwidth, gain_margin, hybrid_deviation, max_pole_real, peak_sensitivity, phase_margin,
)
from fsmc.analysis.frequency import (
    Poles, complementary_sensitivity, disturbance_to_error, estimate_response, frequency_grid,
    frequency_response, gain_db, loop_gain, noise_to_force, phase_deg, poles,
    reference_response, response_at, sensitivity, spectral_abscissa, transfer, white_noise_rms,
)
from fsmc.analysis.robustness import (
    DelayMargin, DiskMargins, SigmaPeaks, delay_margin, disk_margins, input_loop,
    input_sensitivity, sigma_peaks, worst_case,
)
from fsmc.analysis.transparency import (
    Transparency, hybrid_matrix, pair_metrics, pair_stable, transparency, virtual_mass,
)
from fsmc.analysis.margins import LoopReport, Margins, loop_report, margins, siso_margins, siso_report
from fsmc.analysis.linear import (
    LinearModel, OperatingPoint, axis_labels, axis_names, coordinate_names, io_names,
    is_paper_map, linearize,
)

__all__ = [
    "LinearModel", "OperatingPoint", "linearize", "coordinate_names", "axis_names",
    "axis_labels", "io_names", "is_paper_map", "response_at",
    "LoopReport", "Margins", "Poles", "complementary_sensitivity", "disturbance_to_error",
    "estimate_response", "frequency_grid", "frequency_response", "gain_db", "loop_gain",
    "loop_report", "margins", "noise_to_force", "phase_deg", "poles", "reference_response",
    "sensitivity", "siso_margins", "siso_report", "spectral_abscissa", "transfer",
    "white_noise_rms",
    "bandwidth", "gain_margin", "max_pole_real", "peak_sensitivity", "phase_margin",
    "compare",
    "DelayMargin", "DiskMargins", "SigmaPeaks", "delay_margin", "disk_margins", "input_loop",
    "input_sensitivity", "sigma_peaks", "worst_case",
    "Transparency", "hybrid_deviation", "hybrid_matrix", "pair_metrics", "pair_stable", "transparency", "virtual_mass",
]
