"""fsmc: a differentiable JAX simulator and gain tuner for function-space sliding-mode
motion control of interacting systems (Sabanovic et al., IFAC 2007)."""

from fsmc import metrics
from fsmc.controller import Controller
from fsmc.environment import Environment
from fsmc.function_map import EQ26, FunctionMap
from fsmc.gains import Gains, paper_gains
from fsmc.plant import Plant, paper_plant
from fsmc.scenario import Scenario, function_disturbance, paper_scenario
from fsmc.simulate import Trajectory, simulate
from fsmc.evaluate import evaluate
from fsmc.sweep import batch_gains, sweep
from fsmc.tune import random_search, tune
from fsmc.tune_result import TuneResult

__version__ = "0.1.0"

# Submodules with heavier imports (matplotlib, ipywidgets) load on first use: fsmc.study,
# fsmc.reproduce, fsmc.plots, ... (fsmc.tune and fsmc.simulate are the functions).
_LAZY = ("bench", "interaction_plots", "jobs", "plots", "reproduce", "study", "tune_plots",
         "widgets")


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return importlib.import_module(f"fsmc.{name}")
    raise AttributeError(f"module 'fsmc' has no attribute {name!r}")

__all__ = [
    "Controller", "Environment", "EQ26", "FunctionMap", "Gains", "Plant", "Scenario",
    "Trajectory", "function_disturbance", "metrics", "paper_gains", "paper_plant",
    "paper_scenario", "simulate", "evaluate", "sweep", "batch_gains", "tune",
    "random_search", "TuneResult",
]
