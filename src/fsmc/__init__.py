"""fsmc: a differentiable JAX simulator and gain tuner for function-space sliding-mode
motion control of interacting systems (Sabanovic et al., IFAC 2007), for machines of any
number n of single-DOF axes.

The package is layered; each layer imports only the layers above it in this list:

- `fsmc.model`: one sample, no time (plant, axes, sensor, environment, function map, gains,
  controller choices, the sliding-mode law, estimators, scenarios);
- `fsmc.machines`: the catalogue of machines (`Machine`; the paper's platform, a single
  stage, a dual-drive gantry, a Stewart platform);
- `fsmc.rollout`: the closed loop over time (the one step, its driver, simulate, evaluate,
  sweep, metrics, input checks);
- `fsmc.analysis`: the closed loop's exact linearisation and its frequency domain (poles,
  sensitivities, margins), in JAX;
- `fsmc.identification`: records and plant identification from them;
- `fsmc.tuning`: objectives, search, results, checkpoints;
- `fsmc.studies`: the TOML description of a system and of a tuning study;
- `fsmc.viz` and `fsmc.app`: figures, the command line and its jobs.
"""

from fsmc.model.controller import Controller
from fsmc.model.environment import Environment, Operator
from fsmc.model.function_map import EQ26, FunctionMap
from fsmc.model.gains import Gains, paper_gains
from fsmc.model.plant import Plant, paper_plant
from fsmc.model.scenario import Scenario, function_disturbance, paper_scenario, sine_scenario
from fsmc import machines
from fsmc.machines import Machine
from fsmc.devices import use_all_cpu_cores, use_compile_cache
from fsmc.model import references
from fsmc.rollout import metrics
from fsmc.rollout.gradients import value_and_grad
from fsmc.rollout.simulation import Trajectory, simulate
from fsmc.rollout.evaluation import evaluate
from fsmc.rollout.sweeps import batch_gains, sweep
from fsmc import analysis
from fsmc.analysis import linearize
from fsmc.tuning.search import random_search, tune
from fsmc.tuning.baselines import baseline
from fsmc.tuning.pareto import ParetoFront, tune_pareto
from fsmc.tuning.result import TuneResult, load_gains, load_result, save_gains
from fsmc.identification.identify import Identification, identify
from fsmc.studies import study as _study  # noqa: F401 (lets load_gains read a study)

from fsmc._version import __version__  # noqa: E402

# Short names of the modules with heavier imports (matplotlib, ipywidgets), loaded on first
# use: `from fsmc import study` is `fsmc.studies.study`, and so on.
_LAZY = {
    "study": "fsmc.studies.study", "checkpoint": "fsmc.tuning.checkpoint",
    "data": "fsmc.identification.records", "examples": "fsmc.app.examples",
    "objectives": "fsmc.tuning.objectives",
    "plots": "fsmc.viz.plots", "tune_plots": "fsmc.viz.tune_plots",
    "interaction_plots": "fsmc.viz.interaction_plots", "widgets": "fsmc.viz.widgets",
    "bench": "fsmc.app.bench", "jobs": "fsmc.app.jobs", "reproduce": "fsmc.app.reproduce",
    "cli": "fsmc.app.cli", "analysis_plots": "fsmc.viz.analysis_plots",
    "analyze": "fsmc.app.analyze",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return importlib.import_module(_LAZY[name])
    raise AttributeError(f"module 'fsmc' has no attribute {name!r}")


__all__ = ["Machine", "machines", "sine_scenario", "baseline", "tune_pareto", "ParetoFront",
    "Controller", "Environment", "EQ26", "FunctionMap", "Gains", "Operator", "Plant", "Scenario",
    "Trajectory", "function_disturbance", "metrics", "paper_gains", "paper_plant",
    "paper_scenario", "simulate", "evaluate", "sweep", "batch_gains", "tune",
    "random_search", "TuneResult", "references", "value_and_grad", "use_all_cpu_cores", "use_compile_cache",
    "load_gains", "load_result", "save_gains", "identify", "Identification", "analysis",
    "linearize",
]
