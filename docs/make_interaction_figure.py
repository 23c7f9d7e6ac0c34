"""Draw docs/interaction.png: approach, impact and force regulation of the platform on a stiff
and on a soft surface (fsmc.interaction_plots.approach_impact_force).

Run from the repository root:  python docs/make_interaction_figure.py [--horizon 2.0]
"""

import argparse
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import fsmc  # noqa: E402
from fsmc import interaction_plots as iplots  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=float, default=2.0, help="seconds per run")
    ap.add_argument("--out", type=Path, default=Path("docs/interaction.png"))
    args = ap.parse_args()

    plant, gains = fsmc.paper_plant(), fsmc.paper_gains()
    C = float(gains.C[0])
    surface, target, f_ref = np.array([2.0e-6, 2.5e-6, 1.5e-6]), 3.5e-6, 15.0
    ctrl = fsmc.Controller(ideal_sensor=True, saturation="hard")
    runs, envs = {}, {}
    for name, k in (("stiff, k = 1e7 N/m", 1e7), ("soft, k = 1e5 N/m", 1e5)):
        envs[name] = fsmc.Environment.create(position=surface, stiffness=k, damping=1e-4 * k)
        runs[name] = fsmc.simulate(plant, gains.replace(K_f=5.5 * C / k),
                                   iplots.press_scenario(args.horizon, target, f_ref=f_ref),
                                   controller=ctrl, environment=envs[name])
        s = iplots.contact_summary(runs[name], f_ref)
        print(f"{name}: settling {s['settling_time']:.3f} s after impact, "
              f"force error {s['force_error']:.1e} N, rotation force {s['rotation_force']:.1e} N")
    fig = iplots.approach_impact_force(runs, f_ref=f_ref, surfaces=envs,
                                       title=f"force regulation to {f_ref:g} N on a tilted surface")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
