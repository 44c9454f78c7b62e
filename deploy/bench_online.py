"""`wayfast bench online`: the online learner on ground the shipped model has never seen.

The default world is `mudcrust`: dirt tracks after rain with patches of mud under a dry crust (true mu
0.25 against dirt's 0.96), pale plates split by dark cracks, a look the shipped TravNet never saw and reads
as firm ground. `--scenario drifts` is the other such world until TravNet is trained with the drifts:
snowfields with drifts of fresh deep snow, whose look is close to the trodden snow the shipped model
knows (it reads both at about 0.3) while the robot high-centres in it (true mu 0). The bench
1. measures a model on `--frames` frames rendered at seeded poses of the world (deploy.learn.sim_frames):
   masked MAE against the sim's true mu per ground class, and its mean predicted mu, for the new class
   and for the classes it knew;
2. drives `--missions` missions with the shipped model (worlds seed .. seed + missions - 1, the learner paused);
3. drives `--minutes` sim minutes with the learner on, as collect's teleop does (errands, and straight
   across hard ground or into obstacles, a reset after a trap), noting the minutes driven at each push;
4. measures every model the learner pushed (the curve) and drives the same missions with the last one.
JSON: {"before": {...}, "after": {...}, "pushes", "push_bytes" (sent to perception: patches on the model
it served), "push_checkpoint_bytes" (the whole files), "minutes", "curve", ...}; a PNG of the new class's
MAE against minutes driven.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

NEW_CLASS = {"drifts": "deepsnow", "mudcrust": "crustedmud"}
STACK = ["router", "sim", "estimator", "perception", "controller", "learner"]


def class_figures(data: bytes, name: str, scenario: str, seed: int, frames: int) -> dict:
    """{"mae": {class: masked MAE against the true mu}, "mu": {class: mean predicted mu}} on the world's frames."""
    from common.traversability import checkpoint as ckpt
    from common.traversability.models import TravNetModel
    from deploy.learn import sim_frames
    from services.learner.evaluate import evaluate_sim
    from services.sim.terrain import NOMINAL_MU

    net, card = ckpt.load_bytes(data, source=name)
    result, _ = evaluate_sim({name: TravNetModel(net, card, name, "cpu")}, sim_frames(scenario, seed, frames),
                             progress=False, examples=0, true_mu=NOMINAL_MU)
    return {"mae": result["mae"][name], "mu": result["means"][name], "pixels": result["pixels"]}


def control(session, keys, action: str):
    from common import keys as K
    from common.messages import LearnerReply, LearnerRequest
    from common.node import query

    return query(session, keys(K.LEARNER_CONTROL), LearnerRequest(action=action, client="bench online"),
                 LearnerReply, timeout=120)


def missions(session, keys, scenario: str, seeds: list[int], model: str, limit: float, rtf: float) -> dict:
    import numpy as np

    from deploy.mission import run_mission

    results = [run_mission(session, keys, scenario, s, model, time_limit_s=limit, progress=lambda _: None,
                           realtime_factor=rtf) for s in seeds]
    ok = [r for r in results if r.success]
    return {"success_rate": len(ok) / len(results) if results else None, "time_s": float(np.mean([r.time_s for r in ok])) if ok else None,
            "outcomes": [r.outcome for r in results]}


def summary(figures: dict, new: str, missions_figures: dict) -> dict:
    from services.sim.terrain import NOMINAL_MU

    known = [c for c in figures["mae"] if c != new and c in NOMINAL_MU]  # obstacles too: what it knew of them counts
    return {"mae_new_class": figures["mae"].get(new), "mu_new_class": figures["mu"].get(new),
            "mae_known": {c: figures["mae"][c] for c in known}, **missions_figures}


def run(args: argparse.Namespace) -> int:
    from collections import Counter

    import numpy as np
    from tqdm import tqdm

    from common.traversability import checkpoint as ckpt
    from common.traversability.models import DEFAULT_CHECKPOINT
    from deploy.collect import drive_world
    from deploy.mission import stack_on_free_port, wait_for_services
    from services.learner.settings import CollectSettings

    if args.missions < 0 or args.minutes <= 0 or args.frames < 1:
        raise SystemExit("--missions must be >= 0, --minutes > 0 and --frames >= 1")
    new = args.new_class or NEW_CLASS.get(args.scenario)
    if new is None:
        raise SystemExit(f"no new class known for {args.scenario}: name one with --new-class")
    out = Path(args.out)
    (out / "recordings").mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seed, args.seed + args.missions))
    shipped = ckpt.read(DEFAULT_CHECKPOINT)
    print("measuring the shipped model ...", flush=True)
    before_figures = class_figures(shipped, "default", args.scenario, args.seed, args.frames)
    learner = {"buffer_dir": str((out / "learner").resolve()), "start_paused": True}
    # The sim's own pace is the learning drive's (collect's resets name none); each mission names its own.
    overrides = [f"sim.scenario={args.scenario}", f"sim.seed={args.seed}", f"sim.realtime_factor={args.learn_rtf}"]
    with stack_on_free_port(args.profile, out, STACK, overrides, learner=learner) as (launcher, session, keys):
        before = summary(before_figures, new, missions(session, keys, args.scenario, seeds, "default",
                                                       args.time_limit, args.rtf))
        print(f"before: {json.dumps(before)}", flush=True)
        launcher.pause("controller")  # teleop drives now: the idle controller's stop commands would fight it
        control(session, keys, "resume")
        curve, pushes_seen, driven = [], 0, 0.0
        drive = CollectSettings(scenario=args.scenario, seeds=[args.seed], driver="teleop",
                                realtime_factor=args.learn_rtf, seed=args.seed)
        rng, explored, episode = np.random.default_rng(args.seed), Counter(), 0
        bar = tqdm(total=round(args.minutes * 60), desc="driving with the learner (sim s)", unit="s")
        started = time.monotonic()
        while driven < args.minutes * 60:
            chunk = min(60.0, args.minutes * 60 - driven)
            # each chunk from a reset: a robot trapped at the end of the last one would stay there
            episode = drive_world(launcher.client_settings, drive, args.seed, chunk, True, rng,
                                  out / "recordings", [], bar, episode, explored)
            driven = max(driven + 1.0, float(bar.n))  # the bar counts the sim seconds driven; an episode may run past the chunk
            status = control(session, keys, "status").status
            for push in status.pushes[pushes_seen:]:
                curve.append({"minutes": driven / 60, "name": push.name, "bytes": push.bytes,
                              "checkpoint_bytes": push.checkpoint_bytes})
            pushes_seen = len(status.pushes)
        bar.close()
        status = control(session, keys, "pause").status
        launcher.resume("controller")
        if wait_for_services(session, keys, ["controller"], timeout=120):
            raise SystemExit(f"the controller did not come back; see {out / 'services.log'}")
        last = status.pushes[-1].name if status.pushes else "default"
        after_missions = missions(session, keys, args.scenario, seeds, last, args.time_limit, args.rtf)
    models = Path(learner["buffer_dir"]) / "models"
    for point in curve:
        path = models / f"{point['name']}.pt"
        if path.exists():  # the learner keeps its last keep_models pushes
            point.update(class_figures(path.read_bytes(), point["name"], args.scenario, args.seed, args.frames))
    after_figures = curve[-1] if curve and "mae" in curve[-1] else before_figures
    report = {"scenario": args.scenario, "seed": args.seed, "new_class": new, "minutes": driven / 60,
              "wall_s": time.monotonic() - started,
              "before": before, "after": summary(after_figures, new, after_missions), "model_after": last,
              "pushes": len(status.pushes), "push_bytes": int(sum(p.bytes for p in status.pushes)),
              "push_checkpoint_bytes": int(sum(p.checkpoint_bytes for p in status.pushes)),
              "labelled": status.labelled, "rounds": [r.model_dump(mode="json") for r in status.rounds],
              "curve": [{k: v for k, v in p.items() if k != "pixels"} for p in curve]}
    print(json.dumps({k: report[k] for k in ("before", "after", "pushes", "push_bytes", "minutes")}, indent=1))
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=1, default=float))
    plot_curve(report, out / "online_mae.png")
    print(f"plot: {out / 'online_mae.png'}")
    return 0


def plot_curve(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    new = report["new_class"]
    measured = [p for p in report["curve"] if "mae" in p]
    # The running model's MAE holds from one push to the next and to the end of the driving.
    xs = [0.0] + [p["minutes"] for p in measured] + [report["minutes"]]

    def held(first, values):
        values = [first] + values
        return values + values[-1:]

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.step(xs, held(report["before"]["mae_new_class"], [p["mae"].get(new) for p in measured]), "o-", where="post",
            markevery=list(range(len(xs) - 1)), label=f"{new}: masked MAE against the true mu")
    for c, v in report["before"]["mae_known"].items():
        ax.step(xs, held(v, [p["mae"].get(c) for p in measured]), ".--", where="post", alpha=0.5,
                markevery=list(range(len(xs) - 1)), label=c)
    ax.set_xlim(0.0, max(xs) * 1.02 or 1.0)
    ax.set_xlabel("sim minutes driven with the learner")
    ax.set_ylabel("masked MAE")
    pushes = report["pushes"]
    ax.set_title(f"online learning in {report['scenario']} {report['seed']}: {pushes} push{'' if pushes == 1 else 'es'}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def register(benches) -> None:
    p = benches.add_parser("online", help="the online learner on ground the shipped model never saw: MAE and "
                           "missions before and after M sim minutes of driving with it")
    p.add_argument("--scenario", default="mudcrust")
    p.add_argument("--new-class", help="the ground class the shipped model never saw (default: the scenario's)")
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--minutes", type=float, default=10.0, help="sim minutes of driving with the learner on")
    p.add_argument("--missions", type=int, default=3,
                   help="missions before and after (worlds seed, seed + 1, ...); 0: the learner's curve alone")
    p.add_argument("--frames", type=int, default=40,
                   help="rendered frames each model is measured on (crusted mud fills few of them)")
    p.add_argument("--time-limit", type=float, default=120.0)
    p.add_argument("--rtf", type=float, default=0.5, help="sim real-time factor of the missions (TravNet's pace)")
    p.add_argument("--learn-rtf", type=float, default=0.5,
                   help="sim real-time factor while driving to learn: the learner trains on what the sim, estimator "
                        "and perception leave of the CPU, so a slower sim gives it more of a sim minute")
    p.add_argument("--profile", default="sim")
    p.add_argument("--out", default="out/bench_online")
    p.add_argument("--json", dest="json_path")
    p.set_defaults(func=run)
