"""The shipped example record: a run of a stage whose parameters differ from the paper plant's.

`example_record()` simulates that stage (true masses, friction and gravity load below, the
paper gains, ``dob_function``) following a multisine reference, with the 10 nm quantiser and
2 nm of position noise, and returns what a user would log: ``t``, the measured positions
``q1..q3``, the applied forces ``F1..F3`` and the references. ``fsmc identify`` without a
file fits the record shipped in the package (``examples/stage_record.csv``, written by
`write_example`), so the tests know the truth (`TRUE_PLANT`).

Example:
    >>> from fsmc.app import examples
    >>> rec = examples.example_record()
    >>> fsmc.identify(fsmc.paper_plant(), rec).plant.mass      # ~ TRUE_PLANT["mass"]
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import jax
import numpy as np

from fsmc.model.controller import Controller
from fsmc.model.gains import paper_gains
from fsmc.model.plant import paper_plant
from fsmc.model.references import multisine
from fsmc.model.scenario import Scenario
from fsmc.rollout.simulation import simulate

DT = 1e-4
HORIZON = 1.0  # s
_P = paper_plant()
TRUE_PLANT = {  # the stage the record comes from (the controller keeps the paper's nominal model)
    "mass": (np.asarray(_P.mass_nominal) * np.array([1.04, 0.93, 1.12])).tolist(),
    "viscous": (np.asarray(_P.viscous) * np.array([1.3, 1.2, 1.4])).tolist(),
    "coulomb": (np.asarray(_P.coulomb) * np.array([0.8, 0.9, 0.75])).tolist(),
    "gravity_load": (np.asarray(_P.gravity_load) * np.array([1.25, 1.1, 1.3])).tolist(),
    "pos_noise": 2e-9,
}
REFERENCE = dict(amplitudes=[[2.0e-4, 1.5e-4, 1.8e-4], [6e-5, 8e-5, 5e-5], [1.5e-5, 1e-5, 2e-5]],
                 frequencies=[0.7, 2.3, 6.1])  # m per leg, Hz
FILE = "stage_record.csv"


def example_record(horizon: float = HORIZON, *, seed: int = 0) -> dict:
    """The example run as a record (`fsmc.identification.records.read_record`'s form), in float64."""
    with jax.enable_x64(True):
        plant = paper_plant().replace(**TRUE_PLANT)
        ref = multisine(horizon, DT, **REFERENCE)
        sc = Scenario.from_reference(ref, DT)
        traj = simulate(plant, paper_gains(), sc, controller=Controller(estimator="dob_function"),
                        key=jax.random.key(seed))
        return {"dt": DT, "n": sc.n_steps, "q_meas": np.asarray(traj.q_meas),
                "force": np.asarray(traj.force), "q_ref": np.asarray(ref.q),
                "qd_ref": np.asarray(ref.qd), "qdd_ref": np.asarray(ref.qdd)}


def example_path() -> Path:
    """The shipped record (inside the installed package)."""
    return Path(str(resources.files("fsmc") / "examples" / FILE))


def write_example(path=None) -> Path:
    """(Re)write the shipped record (``python -m fsmc.app.examples``)."""
    from fsmc.identification.records import write_record

    rec = example_record()
    path = example_path() if path is None else Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # 10 significant digits: positions are multiples of the 10 nm quantum anyway, and a
    # logger's force resolution is coarser than that
    return write_record(path, {k: rec[k] for k in ("q_meas", "force", "q_ref")}, rec["dt"],
                        digits=10)


if __name__ == "__main__":
    print(write_example())
