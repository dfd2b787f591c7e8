"""Paper 4.1, Figs. 2-5 and Fig. 3: the hand-built individuals in both environments.

The individuals are the s-expression files in ``experiments/individuals/``: the centring
individual (Fig. 2), the right-wall follower (Fig. 4), the searching wall follower (Fig. 5)
and, for reference, the centring individual's evolved core without its hand-made top layer.
Each is run from every start pose of the small corridor and of the large environment (the
first three start poses are the fitness cases of the other experiments).  The paper's
outcome: the centring individual fails on thin obstacles approached from the thin side; the
Fig. 4 follower survives the large environment and bumps into the door of the small one; the
Fig. 5 follower survives both.

Deterministic (the nominal simulator has no noise); ``--seed`` is recorded only.

    python experiments/handbuilt.py [--quick]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

INDIVIDUALS = (
    ("centring", "Fig. 2 centring (core + top layer)",
     "fails on thin obstacles approached from the thin side (large environment)"),
    ("centring_core", "centring core only (IFLTE FR FL TL TR)", None),
    ("wall_follower_right", "Fig. 4 right-wall follower",
     "survives the large environment; bumps into the door of the small one"),
    ("wall_follower_search", "Fig. 5 searching wall follower", "survives both environments"),
)
WORLDS = ("corridor", "large")


def main(argv=None) -> int:
    p = C.parser(__doc__.splitlines()[0])
    args = p.parse_args(argv)
    from gprobot.config import RobotConfig
    from gprobot.sim.simulator import Simulator
    robot = RobotConfig(time_limit_s=30.0) if args.quick else RobotConfig()
    tag = "fig3_handbuilt_quick" if args.quick else "fig3_handbuilt"
    sims = {w: Simulator(w, cases=len(Simulator(w, cases=1).world.start_poses), robot=robot, threads=1)
            for w in WORLDS}
    rows, trajs = [], {}
    for name, label, paper in INDIVIDUALS:
        prog = C.read_individual(name)
        row = {"name": name, "label": label, "file": f"experiments/individuals/{name}.sexpr",
               "program": prog, "paper_outcome": paper, "worlds": {}}
        for w, sim in sims.items():
            d = C.describe_program(sim, prog)
            trs = sim.trajectories(prog)
            trajs[(name, w)] = trs
            d["turning"] = [C.turning_behaviour(t) for t in trs]
            d["survives_all_starts"] = all(r == "time_limit" for r in d["reason"])
            d["survives_fitness_cases"] = all(r == "time_limit" for r in d["reason"][:3])
            d["end_pose"] = [t.pose[-1].tolist() for t in trs]
            d["world_sha256"] = sim.world.sha256
            row["worlds"][w] = d
        rows.append(row)
    sens = sensitivity(robot)
    png = args.out / f"{tag}.png"
    plot(rows, trajs, sims, png)
    doc = {"experiment": "paper 4.1 / Figs. 2-5, Fig. 3: hand-built individuals",
           "command": C.command_line(), "seed": args.seed, "quick": args.quick,
           "time_limit_s": robot.time_limit_s, "individuals": rows, "figure": png.name,
           "sensitivity": sens}
    C.write_json(args.out / f"{tag}.json", doc)
    for r in rows:
        s = "; ".join(f"{w}: {sum(x == 'time_limit' for x in r['worlds'][w]['reason'])}/"
                      f"{len(r['worlds'][w]['reason'])} starts survived" for w in WORLDS)
        print(f"{r['name']:22s} {s}")
    print(f"wrote {png} and {png.with_suffix('.json')}")
    return 0


def sensitivity(robot) -> list[dict]:
    """Why the centring individual's outcome hinges on details the paper does not give.

    The hand-made top layer's distance (MSD 0.70 m, ours, or EDG 0.50 m) and the sonar
    model (5 rays over each +-15 deg cone, the nominal simulator, or 1 ray on each sonar's
    axis, where no ray points straight ahead and a board met end-on is invisible): starts
    survived out of 5 in each environment.
    """
    from gprobot.config import SonarConfig
    from gprobot.sim.simulator import Simulator
    variants = {"core": C.read_individual("centring_core"),
                "core + layer FM <= MSD (ours)": C.read_individual("centring"),
                "core + layer FM <= EDG": "(IFLTE FM EDG TL (IFLTE FR FL TL TR))"}
    out = []
    for rays in (5, 1):
        sims = {w: Simulator(w, cases=5, robot=robot, sonar=SonarConfig(rays=rays), threads=1) for w in WORLDS}
        for label, prog in variants.items():
            row = {"individual": label, "program": prog, "sonar_rays": rays}
            for w, sim in sims.items():
                d = C.describe_program(sim, prog)
                row[w] = {"survived_starts": sum(r == "time_limit" for r in d["reason"]),
                          "survival_s": d["survival_s"], "reason": d["reason"]}
            out.append(row)
    return out


def plot(rows, trajs, sims, png):
    import matplotlib.pyplot as plt
    from gprobot import plot as gplot
    fig, axes = plt.subplots(len(rows), 2, figsize=(13, 3.3 * len(rows)),
                             gridspec_kw={"width_ratios": [1.35, 1.0]}, squeeze=False)
    for i, r in enumerate(rows):
        for j, w in enumerate(WORLDS):
            ax = axes[i, j]
            trs = trajs[(r["name"], w)]
            labels = [f"start {k + 1}: {t.survival_s:.0f} s {t.reason}" for k, t in enumerate(trs)]
            gplot.paths_figure(sims[w].world, trs, ax=ax, labels=labels)
            ax.legend(fontsize=6, loc="upper right" if w == "large" else "lower right")
            ax.set_title(f"{r['label']} - {w}", fontsize=9)
    gplot.save(fig, png)


if __name__ == "__main__":
    sys.exit(main())
