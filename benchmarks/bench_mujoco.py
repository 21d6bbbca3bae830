"""Your agent at real size: every method on one episode of each MuJoCo agent (issue 26, item 1).

For each agent trained by ``benchmarks/bench_mujoco_agents.py`` (``benchmarks/agents/<task>_ppo.zip``:
Hopper-v5, 11 observations; HalfCheetah-v5, 17; Ant-v5 without contact forces, 27; Ant-v5 with them,
105) this runs ``xaiframe compare --gym-id ID --agent ZIP`` in this process, exactly as a user would, with
``lmt``, ``lmt_shap``, ``shap_kernel``, ``lime`` and ``cfe`` (the methods that take a time budget get
``time_budget_s=auto``: the task's control period, so their deadline-miss rate is the share of steps
over it), the fast faithfulness metrics, and one episode of at most ``--steps`` steps. A second run
builds an on-policy tree (``lmt.on_policy``, small settings) to show what the tree the docs recommend
does to the untrusted share. It prints per agent: the episode's return, the LMT's held-out and
on-episode fidelity and untrusted share (default and on-policy), each method's p50 and deadline-miss
rate, and the faithfulness table; ``--json`` writes all of it.

The Ant-v5 without contact forces has no gymnasium id of its own: it is registered here as
``xaiframe_bench/Ant27-v5`` (``include_cfrc_ext_in_observation=False``), the same environment the agent
was trained on.

    python benchmarks/bench_mujoco.py                    # all four agents, 200 steps each
    python benchmarks/bench_mujoco.py --only hopper --steps 1000
    python benchmarks/bench_mujoco.py --only hopper --methods shap_kernel   # one method, no LMT runs

Per method it also prints p95 latency and, for ``shap_kernel``, what its budgeted explanations report
(from the records' extras): the median standard error (``quality.std_error``), the median black-box rows,
the share whose minimum estimate did not fit the time aimed at (``quality.minimum_fits`` false) and the
time aimed at (``budget_target_s``: 80 % of the period under ``"auto"``).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

AGENTS = Path(__file__).resolve().parent / "agents"
TASKS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5",
         "ant27": "xaiframe_bench/Ant27-v5", "ant105": "Ant-v5"}
METHODS = ("lmt", "lmt_shap", "shap_kernel", "lime", "cfe")
BUDGETED = ("shap_kernel", "lime", "cfe")
ON_POLICY = {"episodes": 60, "noise_episodes": 20, "kick_episodes": 20, "rounds": 1, "validation_episodes": 5}


def register_ant27() -> None:
    import gymnasium as gym

    if "xaiframe_bench/Ant27-v5" not in gym.registry:
        gym.register("xaiframe_bench/Ant27-v5", entry_point="gymnasium.envs.mujoco.ant_v5:AntEnv",
                     max_episode_steps=1000, kwargs={"include_cfrc_ext_in_observation": False})


def compare(gym_id: str, zip_path: Path, out: Path, steps: int, methods: tuple[str, ...],
            sets: list[str]) -> tuple[dict[str, Any], float, str]:
    """One ``xaiframe compare`` in this process: its summary, wall seconds and stderr."""
    from xaiframe.cli.main import main

    argv = ["compare", "--gym-id", gym_id, "--agent", str(zip_path), "--explainers", ",".join(methods),
            "--steps", str(steps), "--out", str(out), "--metrics", "fast", "--no-progress"]
    for s in sets:
        argv += ["--set", s]
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = main(argv)
    seconds = time.perf_counter() - t0
    if code not in (0, 3):
        raise RuntimeError(f"compare {gym_id} exited {code}: {err.getvalue()[-2000:]}")
    return json.loads((out / "summary.json").read_text()), seconds, err.getvalue()


def lmt_figures(m: dict[str, Any]) -> dict[str, Any]:
    fid = m.get("fidelity") or {}
    worst = max(fid.get("outputs", {}).items(), key=lambda kv: kv[1]["mae_pct"], default=(None, {}))
    ep = m.get("episode_fidelity") or {}
    return {"held_out_worst": worst[0], "held_out_mae_pct": worst[1].get("mae_pct"),
            "episode_mae_pct": ep.get("worst_mae_pct"), "untrusted_share": ep.get("untrusted_share"),
            "leaves": fid.get("leaves"), "depth": f"{fid.get('min_depth')}-{fid.get('max_depth')}",
            "fit_time_s": m.get("fit_time_s")}


def shap_budget_figures(records: Path) -> dict[str, Any]:
    """Medians of what shap_kernel's budgeted explanations report in their extras (``{}`` without a budget)."""
    df = pd.read_csv(records)
    ex = [json.loads(e) for e in df["extras"].fillna("{}")] if "extras" in df else []
    ex = [e for e in ex if "quality" in e]
    if not ex:
        return {}
    q = [e["quality"] for e in ex]
    return {"std_error_p50": float(np.median([v["std_error"] for v in q])),
            "std_error_p95": float(np.percentile([v["std_error"] for v in q], 95)),
            "rows_p50": float(np.median([v.get("n_rows", np.nan) for v in q])),
            "minimum_not_fitting": float(np.mean([not v.get("minimum_fits", True) for v in q])),
            "designs": {d: int(sum(v.get("design") == d for v in q)) for d in ("rows", "full", "exact")},
            "budget_target_s": ex[0].get("budget_target_s"), "time_budget_s": ex[0].get("time_budget_s"),
            "budget_met": float(np.mean([e["budget_met"] for e in ex]))}


def run_task(task: str, steps: int, work: Path, methods: tuple[str, ...] = METHODS) -> dict[str, Any]:
    zip_path = AGENTS / f"{task}_ppo.zip"
    meta = json.loads((AGENTS / f"{task}_ppo.json").read_text())
    gym_id = TASKS[task]
    sets = [f"{m}.time_budget_s=\"auto\"" for m in BUDGETED if m in methods]
    summary, seconds, err = compare(gym_id, zip_path, work / f"{task}-all", steps, methods, sets)
    traj = pd.read_csv(work / f"{task}-all" / "trajectory.csv")
    out: dict[str, Any] = {"task": task, "gym_id": gym_id, "features": int(meta["obs_dim"]),
                           "outputs": int(meta["act_dim"]), "control_period_s": summary["control_period_s"],
                           "steps": summary["steps"], "episode_return": float(traj["reward"].sum()),
                           "agent_mean_return_5ep": meta.get("mean_return_5ep"),
                           "agent_timesteps": meta.get("timesteps"), "compare_seconds": seconds, "methods": {}}
    first = next((line for line in err.splitlines() if line.startswith("explaining")), None)
    out["first_progress_line"] = first
    for name, m in summary["methods"].items():
        lat = m.get("latency_s") or {}
        f = m.get("faithfulness") or {}
        out["methods"][name] = {"p50_s": lat.get("p50"), "p95_s": lat.get("p95"),
                                "deadline_miss_rate": m.get("deadline_miss_rate"),
                                "fit_time_s": m.get("fit_time_s"), "errors": m.get("errors"),
                                "faithfulness_correlation": f.get("correlation"),
                                "infidelity_scaled": f.get("infidelity_scaled"), "deletion_auc": f.get("deletion_auc")}
    if "shap_kernel" in summary["methods"]:
        out["shap_kernel_budget"] = shap_budget_figures(work / f"{task}-all" / "records" / "shap_kernel.csv")
    if "lmt" not in methods:
        return out
    out["lmt_default"] = lmt_figures(summary["methods"]["lmt"])
    pol, pol_s, _ = compare(gym_id, zip_path, work / f"{task}-on-policy", steps, ("lmt",),
                            [f"lmt.on_policy={json.dumps(ON_POLICY)}"])
    out["lmt_on_policy"] = {**lmt_figures(pol["methods"]["lmt"]), "p50_s": pol["methods"]["lmt"]["latency_s"]["p50"],
                            "compare_seconds": pol_s, "settings": ON_POLICY}
    return out


def us(v: float | None) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v * 1e6:.0f} µs" if v < 1e-3 else f"{v * 1e3:.1f} ms"


def pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def report(r: dict[str, Any]) -> str:
    lines = [f"\n{r['task']} ({r['gym_id']}, {r['features']} features, {r['outputs']} outputs, period "
             f"{r['control_period_s'] * 1e3:.0f} ms): {r['steps']} steps, return {r['episode_return']:.0f} "
             f"(agent's 5-episode mean {r['agent_mean_return_5ep']}), compare {r['compare_seconds']:.0f} s"]
    for label in ("lmt_default", "lmt_on_policy"):
        if label not in r:
            continue
        t = r[label]
        lines.append(f"  {label:<14} held-out MAE {t['held_out_mae_pct']:.2f} % ({t['held_out_worst']}), on the episode "
                     f"{t['episode_mae_pct']:.2f} %, untrusted {pct(t['untrusted_share'])}; {t['leaves']} leaves, "
                     f"depth {t['depth']}, fit {t['fit_time_s']:.1f} s")
    lines.append(f"  {'method':<12} {'p50':>9} {'p95':>9} {'miss':>7} {'corr':>7} {'infid~':>7} {'del':>7}")
    for name, m in r["methods"].items():
        def num(v):
            return "-" if v is None or not np.isfinite(v) else f"{v:.3f}"
        lines.append(f"  {name:<12} {us(m['p50_s']):>9} {us(m.get('p95_s')):>9} {pct(m['deadline_miss_rate']):>7} "
                     f"{num(m['faithfulness_correlation']):>7} {num(m['infidelity_scaled']):>7} "
                     f"{num(m['deletion_auc']):>7}")
    b = r.get("shap_kernel_budget")
    if b:
        lines.append(f"  shap_kernel budget: aims at {us(b['budget_target_s'])} of {us(b['time_budget_s'])}; "
                     f"std error p50 {b['std_error_p50']:.4g} (p95 {b['std_error_p95']:.4g}), rows p50 "
                     f"{b['rows_p50']:.0f}, designs {b['designs']}, minimum over the aim {pct(b['minimum_not_fitting'])}, "
                     f"budget_met {pct(b['budget_met'])}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None, help="comma-separated tasks (default: all four)")
    ap.add_argument("--steps", type=int, default=200, help="steps of the explained episode (default 200)")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help=f"comma-separated methods (default: {','.join(METHODS)}; without lmt no LMT runs)")
    ap.add_argument("--json", default=None, help="write the figures to this file")
    args = ap.parse_args(argv)
    register_ant27()
    tasks = args.only.split(",") if args.only else list(TASKS)
    missing = [t for t in tasks if not (AGENTS / f"{t}_ppo.zip").is_file()]
    if missing:
        print(f"no agent for {', '.join(missing)}: train it with benchmarks/bench_mujoco_agents.py", file=sys.stderr)
        return 2
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-mujoco-") as tmp:
        for t in tasks:
            r = run_task(t, args.steps, Path(tmp), tuple(args.methods.split(",")))
            results.append(r)
            print(report(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
