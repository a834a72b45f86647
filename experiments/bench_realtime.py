"""Step latency of the exported real-time controller on one CPU core, against SciPy SLSQP.

    python experiments/bench_realtime.py [--bundle outputs/bundle] [--points 500 2000 10000]
        [--versus <another bundle>] [--versus-rev <git revision>]

States: the `paper` scenario as the controller drives it in C MuJoCo (40 Hz, 18 s), replayed
open loop; at each state the cameras' cloud has N points: 1/4 on the obstacles' visible
surfaces, 1/4 on the robot's own capsules (removed by the filter), 1/2 background (floor and
walls of the room, outside the arms' vicinity). Per N, over the replayed steps:
- `ours`: the controller as the bundle ships it (env network only for links within `env_gate`
  of the cloud, on the `candidates` points nearest each, float32 networks; arm-arm rows at or
  above `self_gate` dropped before their backward pass; a pairwise self network only on the
  capsule pairs `self_margin` leaves in reach of a row; dual Newton QP);
- `ours_numpy`: the same controller with every stage in numpy (`kernels="numpy"`: none of
  the C kernels of gms_jax/realtime/native), for `speedup_kernels_p50` / `_p99`;
- `full`: the env network on every filtered point, every link, float64 (the JAX controller);
- `slsqp_paper`: the paper's step: the env network on every filtered point (float32, as the
  reference's torch networks), the QP's nonlinear rows solved by SciPy SLSQP from dq = 0 with
  maxiter 2 (the reference code), every evaluation running the networks at q + dq;
- `slsqp_same_points`: SLSQP as above on our points (candidates, gate): the solver alone;
- `versus_rev` (with `--versus-rev R`): the controller of git revision R (its
  gms_jax/realtime, imported under another name, its C kernels built as its setup.py builds
  them: `controller_at`) with this bundle as it ships, to time a change of the code against
  the code before it in one run (with its dq's largest difference from ours,
  `versus_rev_max_abs_ddq`);
- `versus` (with `--versus B`): bundle B's controller as it ships, on the same states and
  clouds, to compare two bundles' networks on this machine in one run;
latency p50 / p99 / max [us] over `--rounds` replays, the variants interleaved step by step
(`rounds`: so that the machine's slow spells fall on all alike), the mean time per stage,
`ratio_vs_slsqp` = slsqp_paper p50 / ours p50 (`ratio_vs_slsqp_rounds`: the same per
round; `ratio_vs_slsqp_same_points` beside it), the same
latencies and ratio over only the steps where the filter keeps points (`obstacle_near`: an
obstacle in the arms' vicinity, so the env network and its rows run; on the others the step is
IK, filter, d_self and the QP), and the effect of the shortcuts on dq against `full`: all of
ours together (`shortcuts_*`) and each alone (`shortcut_effects`: the env gate, the self gate,
the self margin's pair pruning, the candidates, half as many candidates, float32 networks, the
float32 filter), as the largest |ddq| and the shares of steps where it exceeds 1e-6 and 1e-4
rad. Pinned to one core with one BLAS thread. `alone`: `ours` by itself in fresh processes that
only load the bundle and the clouds (`solo_runs`, as the robot's controller process: the other
variants' steps do not evict its weights from the caches between its steps), with glibc's
default allocator and set up as the real-time loop (`keep_memory`: glibc keeps what a step
frees, `gms_jax.realtime.process`), taken in turn twice, with their minor page faults per step;
`slsqp_paper_alone` the paper's step so (`keep_memory`), and `ratio_vs_slsqp_alone` = its p50 /
ours' alone p50 (the interleaved `ratio_vs_slsqp` gives the shorter step the colder caches:
the other variants' steps run between two of its steps); this process is then set up so,
and every variant is timed so (`minor_faults_per_step`, each variant's last round). Prints one
JSON object and writes results/bench_realtime.json, and beside it bench_realtime.png (the
latency distributions of ours, the exact step and the paper's step per N).
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # (process.BLAS_THREAD_VARS: set before numpy loads)

import argparse  # noqa: E402
import gc  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from gms_jax.checks import positive_int  # noqa: E402
from gms_jax.provenance import atomic_write_text, cpu_name, git_revision  # noqa: E402
from gms_jax.realtime import Controller, native  # noqa: E402
from gms_jax.realtime.bundle import BundleError, read_bundle  # noqa: E402
from gms_jax.realtime.process import configure_process, minor_faults  # noqa: E402


def clouds_for(rt: Controller, states, n: int, seed: int) -> list[np.ndarray]:
    """Per state, n camera points (module docstring)."""
    import jax
    import jax.numpy as jnp

    from gms_jax.perception.cloud import sample_obstacle_cloud

    rng = np.random.default_rng(seed)
    n_obs, n_robot = n // 4, n // 4
    n_bg = n - n_obs - n_robot
    out = []
    for k, (q, centres) in enumerate(zip(states["q"], states["obstacles"], strict=True)):
        pts, mask = sample_obstacle_cloud(
            jax.random.PRNGKey(seed + k), jnp.asarray(centres[:2]), jnp.full(2, 0.03),
            jnp.ones(2, bool), n_per_obstacle=n_obs // 2 + 1,
        )  # fmt: skip
        obs = np.asarray(pts)[np.asarray(mask)][:n_obs]
        a, b = rt._capsules(rt.chain.frames(q))
        a, b = a.reshape(-1, 3), b.reshape(-1, 3)
        c = rng.integers(0, a.shape[0], n_robot)
        u = rng.normal(size=(n_robot, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        radius = rt.cap_r_flat[c, 0]
        robot = a[c] + rng.uniform(0, 1, (n_robot, 1)) * (b[c] - a[c]) + radius[:, None] * u
        floor = np.column_stack([rng.uniform(-1.0, 2.0, n_bg), rng.uniform(-2.0, 1.5, n_bg),
                                 np.full(n_bg, -0.75)])  # fmt: skip
        wall = rng.random(n_bg) < 0.5
        floor[wall, 0], floor[wall, 2] = 2.0, rng.uniform(-0.75, 1.5, wall.sum())
        cloud = np.concatenate([obs, robot, floor])
        out.append(cloud[rng.permutation(cloud.shape[0])])
    return out


def controller_at(rev: str) -> type:
    """The `Controller` class of gms_jax/realtime at git revision `rev`: the package's files
    from `git show`, imported as the package `_realtime_<sha>.realtime` (its imports of
    gms_jax.realtime renamed; the rest of gms_jax is today's), with the C kernels of its
    gms_jax/realtime/native built as its setup.py lists them, with its FLAGS."""
    import importlib
    import subprocess
    import sys
    import tempfile

    def git(*a):
        return subprocess.run(["git", *a], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parent.parent).stdout  # fmt: skip

    name = f"_realtime_{git('rev-parse', '--short', rev).strip()}"
    root = Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    package = root / name / "realtime"
    package.mkdir(parents=True)
    (root / name / "__init__.py").write_text("")
    for path in git("ls-tree", "-r", "--name-only", rev, "gms_jax/realtime/").split():
        if not path.endswith((".py", ".c", ".h")):
            continue
        text = git("show", f"{rev}:{path}").replace("gms_jax.realtime", f"{name}.realtime")
        target = package / Path(path).relative_to("gms_jax/realtime")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
    _build_kernels(git("show", f"{rev}:setup.py"), package / "native")
    sys.path.insert(0, str(root))
    return importlib.import_module(f"{name}.realtime").Controller


def _build_kernels(setup_py: str, native: Path) -> None:
    """Builds the kernels that `setup_py` (a setup.py's text) lists in KERNELS from their
    sources in `native`, with its FLAGS, as extension modules of this Python (as setuptools
    compiles and links them: -shared -fPIC against Python.h and numpy's headers, which the
    kernels of revisions before step.c took numpy's C API do not read)."""
    import ast
    import subprocess
    import sysconfig

    assigned = {target.id: node.value for node in ast.parse(setup_py).body
                if isinstance(node, ast.Assign) for target in node.targets
                if isinstance(target, ast.Name)}  # fmt: skip
    kernels, flags = ast.literal_eval(assigned["KERNELS"]), ast.literal_eval(assigned["FLAGS"])
    cc = (sysconfig.get_config_var("CC") or "cc").split()
    include, suffix = sysconfig.get_paths()["include"], sysconfig.get_config_var("EXT_SUFFIX")
    for kernel in kernels:
        source, module = native / f"{kernel}.c", native / f"_{kernel}{suffix}"
        subprocess.run([*cc, *flags, "-shared", "-fPIC", f"-I{include}", f"-I{np.get_include()}",
                        str(source), "-o", str(module)], check=True)  # fmt: skip


_FRESH = """
import json, sys
sys.path.insert(0, sys.argv[1])
from bench_realtime import Controller, configure_process, np, replay  # one BLAS thread
bundle, data, core = sys.argv[2], np.load(sys.argv[3]), sys.argv[5]
options = json.loads(sys.argv[4])
configure_process(core=None if core == "None" else int(core), keep_memory=sys.argv[7] == "keep")
rt = Controller.from_bundle(bundle, **options)
states = {"q": data["q"], "poses": data["poses"]}
out = {}
for n in json.loads(sys.argv[6]):
    clouds = np.split(data[f"points_{n}"], data[f"offsets_{n}"])
    first, second = replay(rt, states, clouds), replay(rt, states, clouds)
    out[n] = {"latency_us": [*first[0], *second[0]], "faults_per_step": second[4]}
print(json.dumps(out))
"""


MODES = {"default_allocator": "default", "keep_memory": "keep"}


def solo_runs(bundle: Path, options: dict, states, clouds_n: dict, core, runs: int = 2,
              modes=tuple(MODES)) -> dict:  # fmt: skip
    """`ours` alone in fresh processes that only load the bundle and the clouds, as the
    robot's controller process (numpy only, one core): one with glibc's default allocator
    and one set up as the real-time loop (`keep_memory`), taken in turn `runs` times, two
    replays of the states per N each. Per mode and N: the latencies of all replays and the
    minor page faults per step in the last one. (In this benchmark's own process JAX's
    large blocks, once freed, have already raised glibc's dynamic mmap threshold.)"""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        arrays = {"q": states["q"], "poses": states["poses"]}
        for n, clouds in clouds_n.items():
            arrays[f"points_{n}"] = np.concatenate(clouds)
            arrays[f"offsets_{n}"] = np.cumsum([len(c) for c in clouds])[:-1]
        path = Path(tmp) / "states.npz"
        np.savez(path, **arrays)
        here = str(Path(__file__).resolve().parent)
        args = [here, str(bundle), str(path), json.dumps(options), str(core),
                json.dumps(list(clouds_n))]  # fmt: skip
        out: dict[str, dict] = {mode: {} for mode in modes}
        for _ in range(runs):
            for mode in modes:
                flag = MODES[mode]
                run = subprocess.run([sys.executable, "-c", _FRESH, *args, flag],
                                     capture_output=True, text=True, check=True)  # fmt: skip
                for n, r in json.loads(run.stdout).items():
                    seen = out[mode].setdefault(int(n), {"latency_us": []})
                    seen["latency_us"] += r["latency_us"]
                    seen["faults"] = r["faults_per_step"]
    return {mode: {n: stats(np.asarray(r["latency_us"])) | {"minor_faults_per_step": r["faults"]}
                   for n, r in by_n.items()}
            for mode, by_n in out.items()}  # fmt: skip


def replay(rt: Controller, states, clouds):
    """Steps through the states; latency [us], dq per step, stage means [us], per step
    whether the filter kept points (an obstacle in the arms' vicinity), and the minor page
    faults per step."""
    rt.reset()
    lat, dqs, near = [], [], []
    stages: dict[str, float] = {}
    before = minor_faults()
    for q, pose, cloud in zip(states["q"], states["poses"], clouds, strict=True):
        dq, info = rt.step(q, cloud, pose)
        lat.append(info.latency_s * 1e6)
        dqs.append(dq)
        near.append(info.n_kept > 0)
        for name, v in info.stages_s.items():
            stages[name] = stages.get(name, 0.0) + v * 1e6 / len(clouds)
    faults = (minor_faults() - before) / len(clouds)
    stages = {k: round(v, 1) for k, v in stages.items()}
    return np.asarray(lat), np.asarray(dqs), stages, np.asarray(near), faults


def rounds(controllers: dict[str, Controller], states, clouds, n: int):
    """n replays of the states by every controller, interleaved: at each state each controller
    steps in turn (the order reversed every other round), so that the machine's slow spells
    fall on all alike. Per controller: the latencies of all rounds, dq and the stage means of
    the first round, the vicinity flags of all rounds and the minor page faults per step of
    the last round (the first steps grow the heap)."""
    lat: dict[str, list[float]] = {k: [] for k in controllers}
    near: dict[str, list[bool]] = {k: [] for k in controllers}
    dqs: dict[str, list[np.ndarray]] = {k: [] for k in controllers}
    stages: dict[str, dict[str, float]] = {k: {} for k in controllers}
    faults = dict.fromkeys(controllers, 0)
    order = list(controllers.items())
    for r in range(n):
        for rt in controllers.values():
            rt.reset()
        for q, pose, cloud in zip(states["q"], states["poses"], clouds, strict=True):
            for name, rt in order if r % 2 == 0 else order[::-1]:
                before = minor_faults()
                dq, info = rt.step(q, cloud, pose)
                if r == n - 1:
                    faults[name] += minor_faults() - before
                lat[name].append(info.latency_s * 1e6)
                near[name].append(info.n_kept > 0)
                if r == 0:
                    dqs[name].append(dq)
                    for stage, v in info.stages_s.items():
                        stages[name][stage] = stages[name].get(stage, 0.0) + v * 1e6 / len(clouds)
    return {name: (np.asarray(lat[name]), np.asarray(dqs[name]),
                   {k: round(v, 1) for k, v in stages[name].items()}, np.asarray(near[name]),
                   faults[name] / len(clouds))
            for name in controllers}  # fmt: skip


def dq_effect(dq: np.ndarray, ref: np.ndarray) -> dict:
    """How far dq (steps, 14) is from the reference step's."""
    diff = np.abs(dq - ref).max(axis=1)
    return {"max_abs_ddq": float(diff.max()), "steps_differing_1e-6": float(np.mean(diff > 1e-6)),
            "steps_differing_1e-4": float(np.mean(diff > 1e-4))}  # fmt: skip


def stats(lat: np.ndarray) -> dict:
    return {"p50_us": float(np.percentile(lat, 50)), "p99_us": float(np.percentile(lat, 99)),
            "max_us": float(lat.max())}  # fmt: skip


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", type=Path, default=Path("outputs/bundle"))
    parser.add_argument("--points", type=positive_int, nargs="+", default=[500, 2000, 10000])
    parser.add_argument("--states", type=positive_int, default=240, help="replayed steps per N")
    parser.add_argument("--candidates", type=int, default=None,
                        help="env network points per link (default: the bundle's)")  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rounds", type=positive_int, default=3,
                        help="replays, the variants interleaved")  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("results/bench_realtime.json"))
    parser.add_argument("--versus-rev", default=None,
                        help="a git revision whose controller is timed in turn")  # fmt: skip
    parser.add_argument("--versus", type=Path, default=None,
                        help="another bundle, timed in turn with this one")  # fmt: skip
    args = parser.parse_args()
    for path in [p for p in (args.bundle, args.versus) if p is not None]:
        try:
            read_bundle(path)
        except BundleError as e:
            parser.error(str(e))
    pinned = configure_process(core="first", keep_memory=False)

    from gms_jax.robot import load_dual_arm
    from gms_jax.sim import paper_scenario
    from gms_jax.sim.realtime_loop import run_loop

    mine = {"deadline_s": 10.0} | ({} if args.candidates is None else
                                   {"candidates": args.candidates})  # fmt: skip
    every = {"candidates": None, "env_gate": None, "self_gate": None, "self_margin": None,
             "filter_dtype": "float64", "deadline_s": 10.0}  # fmt: skip
    slsqp = {"qp_solver": "slsqp", "slsqp_maxiter": 2}
    exact = every | {"net_dtype": "float64"}  # the JAX controller's step
    ours = Controller.from_bundle(args.bundle, **mine)
    variants = {
        "ours_numpy": Controller.from_bundle(args.bundle, kernels="numpy", **mine),
        "full": Controller.from_bundle(args.bundle, **exact),
        "slsqp_paper": Controller.from_bundle(args.bundle, net_dtype="float32", **every, **slsqp),
        "slsqp_same_points": Controller.from_bundle(args.bundle, **mine, **slsqp),
    }
    if args.versus is not None:
        variants["versus"] = Controller.from_bundle(args.versus, **mine)
    if args.versus_rev is not None:
        variants["versus_rev"] = controller_at(args.versus_rev).from_bundle(args.bundle, **mine)
    alone = {  # each shortcut of ours on its own, against `full`
        "env_gate": {"env_gate": ours.env_gate},
        "self_gate": {"self_gate": ours.self_gate},
        "self_margin": {"self_margin": ours.self_margin},
        "candidates": {"candidates": ours.candidates},
        "half_candidates": {"candidates": max(1, (ours.candidates or 2) // 2)},
        "float32": {"net_dtype": "float32"},
        "filter_float32": {"filter_dtype": "float32"},
    }
    alone = {name: Controller.from_bundle(args.bundle, **(exact | kw))
             for name, kw in alone.items()}  # fmt: skip
    run = run_loop(ours, paper_scenario(load_dual_arm()), rate_hz=40.0, duration_s=18.0,
                   realtime=False)  # fmt: skip
    pick = np.linspace(0, run.steps - 1, args.states).round().astype(int)
    poses = np.zeros((run.steps, 2, 4, 4))
    tp, centres = run.targets, run.obstacles
    from gms_jax.sim.scenario import R_DOWN, base_frames

    rot = base_frames(load_dual_arm())[:, :3, :3] @ R_DOWN  # the paper's tool orientation
    poses[:, :, :3, :3], poses[:, :, :3, 3], poses[:, :, 3, 3] = rot, tp, 1.0
    states = {"q": run.q[pick], "poses": poses[pick], "obstacles": centres[pick]}
    manifest = json.loads((args.bundle / "manifest.json").read_text())
    result = {
        "platform": "cpu", "cpu": cpu_name(), "cores_used": 1, "numpy": np.__version__,
        "git_revision": git_revision(), "bundle": str(args.bundle),
        **({} if args.versus is None else {"versus": str(args.versus)}),
        **({} if args.versus_rev is None else {"versus_rev": args.versus_rev}),
        "env_net": manifest["networks"]["env"]["net"],
        "self_net": manifest["networks"]["self"]["net"],
        "controller": manifest["controller"],
        "ours": {"candidates": ours.candidates, "env_gate": ours.env_gate,
                 "self_gate": ours.self_gate, "self_margin": ours.self_margin,
                 "net_dtype": str(ours.env_net.dtype), "filter_dtype": str(ours.filter_dtype)},
        "kernels": native.available(), "simd": native.simd(),
        "states": len(pick), "rounds": args.rounds,
        "cloud": "1/4 obstacle surfaces, 1/4 robot surface, 1/2 room",
        "points": {},
    }  # fmt: skip
    panels = {}
    clouds_n = {n: clouds_for(ours, states, n, args.seed) for n in args.points}
    gc.collect()
    gc.freeze()  # as the real-time loop: the collector never scans JAX's objects mid-step
    solo = solo_runs(args.bundle, mine, states, clouds_n, pinned.core)
    paper_step = {"net_dtype": "float32", **every, **slsqp}
    solo_paper = solo_runs(args.bundle, paper_step, states, clouds_n, pinned.core,
                           modes=("keep_memory",))["keep_memory"]  # fmt: skip
    setup = configure_process(core=None, keep_memory=True)
    result["process"] = setup.to_dict() | {"core": pinned.core}
    for n, clouds in clouds_n.items():
        runs = rounds({"ours": ours, **variants}, states, clouds, args.rounds)
        lat, dq, stages, near, faults = runs.pop("ours")
        ref = runs["full"][1]
        together = dq_effect(dq, ref)
        effects = {
            name: dq_effect(replay(rt, states, clouds)[1], ref) for name, rt in alone.items()
        }
        panels[f"{n:,} points"] = {"ours": lat, "exact step": runs["full"][0],
                                   "paper's step (SLSQP)": runs["slsqp_paper"][0]}  # fmt: skip
        p50 = {name: np.percentile(r[0], 50) for name, r in runs.items()}
        paper_lat = runs["slsqp_paper"][0]
        paper_by_round, ours_by_round = (np.percentile(x.reshape(args.rounds, -1), 50, axis=1)
                                         for x in (paper_lat, lat))  # fmt: skip
        vicinity = {  # the steps where the filter keeps points (the same states for both)
            "share_of_steps": float(near.mean()), "ours": stats(lat[near]),
            "slsqp_paper": stats(paper_lat[near]),
            "ratio_vs_slsqp": float(np.percentile(paper_lat[near], 50)
                                    / np.percentile(lat[near], 50)),
        } if near.any() else {"share_of_steps": 0.0}  # fmt: skip
        by_rev = {} if "versus_rev" not in runs else {
            "stages_mean_us_versus_rev": runs["versus_rev"][2],
            "versus_rev_max_abs_ddq": float(np.abs(runs["versus_rev"][1] - dq).max()),
            "speedup_vs_rev_p50": float(p50["versus_rev"] / np.percentile(lat, 50)),
            "speedup_vs_rev_p99": float(np.percentile(runs["versus_rev"][0], 99)
                                        / np.percentile(lat, 99)),
        }  # fmt: skip
        result["points"][str(n)] = {
            "ours": stats(lat), **{name: stats(r[0]) for name, r in runs.items()},
            "ratio_vs_slsqp": float(p50["slsqp_paper"] / np.percentile(lat, 50)),
            "ratio_vs_slsqp_rounds": (paper_by_round / ours_by_round).tolist(),
            "ratio_vs_slsqp_same_points": float(p50["slsqp_same_points"]
                                                / np.percentile(lat, 50)),
            "speedup_kernels_p50": float(p50["ours_numpy"] / np.percentile(lat, 50)),
            "speedup_kernels_p99": float(np.percentile(runs["ours_numpy"][0], 99)
                                         / np.percentile(lat, 99)),
            "kernels_max_abs_ddq": float(np.abs(runs["ours_numpy"][1] - dq).max()),
            "stages_mean_us": stages,
            "minor_faults_per_step": {"ours": faults, **{k: r[4] for k, r in runs.items()}},
            "alone": {mode: by_n[n] for mode, by_n in solo.items()},
            "slsqp_paper_alone": solo_paper[n],
            "ratio_vs_slsqp_alone": float(solo_paper[n]["p50_us"]
                                          / solo["keep_memory"][n]["p50_us"]),
            "obstacle_near": vicinity,
            "stages_mean_us_slsqp_paper": runs["slsqp_paper"][2],
            "stages_mean_us_ours_numpy": runs["ours_numpy"][2],
            **({"stages_mean_us_versus": runs["versus"][2]} if "versus" in runs else {}),
            **by_rev,
            **{f"shortcuts_{k}": v for k, v in together.items()},
            "shortcut_effects": effects,
        }  # fmt: skip
    result["goals"] = {"p99_us_at_2000": 1000.0, "ratio_vs_slsqp": 20.0}
    atomic_write_text(args.out, json.dumps(result, indent=2))
    from gms_jax.viz import latency_figure

    title = f"real-time step latency, one core ({result['cpu']}, {result['git_revision']})"
    latency_figure(args.out.with_suffix(".png"), panels, 1000.0, title)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
