"""The runner: drive an agent in an environment and explain every step with every chosen method.

The black box keeps control; explainers run beside it, one after another on
the same state, each timed (wall-clock timestamps in ns since the epoch and a
monotonic latency). Every explanation is streamed to the run folder as it is
produced (format in :mod:`xaiframe.records`), so an interrupted run keeps
everything up to its last step. An explainer that fails to fit is reported and
left out; one that raises on a step gets an error record for that step and the
run goes on.
"""
from __future__ import annotations

import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .blackbox import BlackBox
from .environment import EnvSpec, XaiEnv
from .explainer import Explainer, FitData
from .records import RUN_FORMAT, RUN_FORMAT_VERSION, RecordWriter, TrajectoryWriter, read_run, write_json
from .rollout import rollout_states
from .summary import action_change, summarize_method

__all__ = ["run_explained", "compare", "summarize_run", "default_out_dir"]


def _progress(total: int | None, enabled: bool, desc: str):
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="step", file=sys.stderr, leave=False)


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".replace("\n", " ")[:500]


def default_out_dir(env_name: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{env_name}-{stamp}"


def summarize_run(run_dir: str | Path) -> dict[str, Any]:
    """Compute ``summary.json``'s content from a run folder's records (also for interrupted runs)."""
    run_dir = Path(run_dir)
    meta, trajectory, records = read_run(run_dir)
    fit_info = meta.get("methods", {})
    summary: dict[str, Any] = {
        "env": meta["env"],
        "agent": meta["agent"],
        "episodes": int(trajectory["episode"].nunique()) if len(trajectory) else 0,
        "steps": int(len(trajectory)),
        "control_period_s": float(meta["control_period_s"]),
        "finished": bool(meta.get("finished", False)),
        "methods": {},
    }
    names = list(meta["action_names"])
    if len(trajectory) and all(f"action.{n}" in trajectory for n in names):
        ac = action_change(trajectory["episode"].to_numpy(), trajectory[[f"action.{n}" for n in names]].to_numpy(),
                           np.asarray(meta["action_low"], dtype=np.float64),
                           np.asarray(meta["action_high"], dtype=np.float64))
        summary["action_change"] = {"mean_abs_change": ac["mean_abs_change"],
                                    "per_action": dict(zip(names, ac["per_action"]))}
    for method, info in fit_info.items():
        if info.get("fit_error"):
            summary["methods"][method] = {"kind": info["kind"], "n": 0, "errors": 1, "fit_error": info["fit_error"]}
            continue
        entry = dict(info.get("extras", {}))
        entry.update(summarize_method(records[method], info["kind"], meta["feature_names"], meta["action_names"],
                                      float(meta["control_period_s"])))
        entry["fit_time_s"] = info.get("fit_time_s")
        summary["methods"][method] = entry
    return summary


def run_explained(
    env: XaiEnv,
    black_box: BlackBox,
    explainers: Mapping[str, Explainer],
    out_dir: str | Path,
    *,
    episodes: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
    fit_episodes: int = 5,
    env_name: str = "",
    agent_name: str = "",
    progress: bool = True,
    log=None,
) -> dict[str, Any]:
    """Fit ``explainers`` and run ``episodes`` seeded episodes, explaining every step; returns the summary.

    Episode ``i`` starts from ``env.reset(seed=seed + i)``; the explainers are
    fitted on states sampled from ``env`` plus the agent's states over
    ``fit_episodes`` other episodes (seeds ``seed + 100000 + j``).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be at least 1, got {max_steps}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "records").mkdir(exist_ok=True)
    say = log or (lambda msg: print(msg, file=sys.stderr))
    env_name = env_name or type(env).__name__
    agent_name = agent_name or black_box.name

    meta: dict[str, Any] = {
        "format": RUN_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "env": env_name,
        "agent": agent_name,
        "seed": int(seed),
        "episodes_requested": int(episodes),
        "max_steps": max_steps,
        "fit_episodes": int(fit_episodes),
        "control_period_s": float(env.control_period_s),
        "feature_names": list(env.feature_names),
        "feature_units": list(env.feature_units or ("",) * len(env.feature_names)),
        "action_names": list(env.action_names),
        "action_units": list(env.action_units or ("",) * len(env.action_names)),
        "state_low": np.asarray(env.state_low).tolist(),
        "state_high": np.asarray(env.state_high).tolist(),
        "action_low": np.asarray(env.action_low).tolist(),
        "action_high": np.asarray(env.action_high).tolist(),
        "started_at": datetime.now(timezone.utc).isoformat(),
        "finished": False,
        "methods": {},
    }
    write_json(out / "run.json", meta)

    # ---------------------------------------------------------------- fitting
    say(f"collecting agent trajectories for fitting ({fit_episodes} episodes)")
    traj = rollout_states(env, black_box, fit_episodes, seed=seed + 100_000, max_steps=max_steps) if fit_episodes else None
    data = FitData(domain=env, trajectory_states=traj, env_name=env_name)
    fitted: dict[str, Explainer] = {}
    for name, explainer in explainers.items():
        entry: dict[str, Any] = {"kind": explainer.tags.kind, "class": f"{type(explainer).__module__}.{type(explainer).__name__}",
                                 "params": {k: repr(v) for k, v in explainer.get_params().items()},
                                 "tags": dict(vars(explainer.tags))}
        say(f"fitting {name} ...")
        t0 = time.perf_counter()
        try:
            explainer.fit(black_box, data)
        except Exception as exc:  # noqa: BLE001 - a failing plugin must not stop the comparison
            entry["fit_error"] = _error_text(exc)
            say(f"  {name} failed to fit and is left out: {entry['fit_error']}")
            if log is None and "--debug" in sys.argv:
                traceback.print_exc()
        else:
            entry["fit_time_s"] = time.perf_counter() - t0
            try:
                entry["extras"] = explainer.summary_extras()
            except Exception as exc:  # noqa: BLE001
                entry["extras"] = {"summary_error": _error_text(exc)}
            fitted[name] = explainer
            say(f"  {name} fitted in {entry['fit_time_s']:.2f} s")
        meta["methods"][name] = entry
        write_json(out / "run.json", meta)

    # ---------------------------------------------------------------- running
    writers = {n: RecordWriter(out / "records" / f"{n}.csv", n, e.tags.kind, env.feature_names, env.action_names)
               for n, e in fitted.items()}
    traj_writer = TrajectoryWriter(out / "trajectory.csv", env.feature_names, env.action_names)
    per_episode = max_steps or getattr(getattr(env, "spec", None), "max_episode_steps", None)
    bar = _progress(episodes * per_episode if per_episode else None, progress, f"explaining {env_name}")
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            step = 0
            done = False
            while not done and (max_steps is None or step < max_steps):
                x = np.asarray(obs, dtype=np.float64)
                action = black_box(x[None, :])[0]
                sim_time = step * env.control_period_s
                for name, explainer in fitted.items():
                    wall0 = time.time_ns()
                    t0 = time.perf_counter_ns()
                    try:
                        expl = explainer.explain(x)
                        err = ""
                    except Exception as exc:  # noqa: BLE001
                        expl, err = None, _error_text(exc)
                    t1 = time.perf_counter_ns()
                    writers[name].write(ep, step, sim_time, wall0, time.time_ns(), (t1 - t0) * 1e-9, x, action,
                                        expl, err)
                obs, reward, terminated, truncated, _ = env.step(env.unscale_action(action).astype(np.float32))
                traj_writer.write(ep, step, sim_time, float(reward), x, action)
                done = bool(terminated or truncated)
                step += 1
                bar.update(1)
    finally:
        bar.close()
        for w in writers.values():
            w.close()
        traj_writer.close()

    # extras that depend on the explanations made (e.g. a counterfactual explainer's validity) are final now
    for name, explainer in fitted.items():
        try:
            meta["methods"][name]["extras"] = explainer.summary_extras()
        except Exception as exc:  # noqa: BLE001
            meta["methods"][name]["extras"] = {"summary_error": _error_text(exc)}
    meta["finished"] = True
    meta["finished_at"] = datetime.now(timezone.utc).isoformat()
    write_json(out / "run.json", meta)
    summary = summarize_run(out)
    write_json(out / "summary.json", summary)
    return summary


def compare(
    env: str = "pendulum",
    explainers: Iterable[str] | None = None,
    *,
    params: Mapping[str, Mapping[str, Any]] | None = None,
    episodes: int = 1,
    max_steps: int | None = None,
    seed: int = 0,
    out_dir: str | Path | None = None,
    fit_episodes: int | None = None,
    progress: bool = True,
    log=None,
) -> tuple[dict[str, Any], Path]:
    """Compare installed explainers on an installed environment and its shipped agent.

    ``explainers`` are plugin names (default: every installed explainer);
    ``params[name]`` are constructor keyword arguments, applied over the
    environment's own defaults for that explainer; explainers that take a
    ``random_state`` get ``seed`` unless one is given, so the whole comparison
    is reproducible from ``seed``. ``fit_episodes`` defaults to the
    environment's own (``EnvSpec.fit_episodes``). Returns ``(summary, run_dir)``.
    """
    from .plugins import explainers as installed, get_environment, get_explainer

    spec: EnvSpec = get_environment(env)
    names = list(explainers) if explainers is not None else sorted(installed())
    classes = {n: get_explainer(n) for n in names}  # unknown names fail before any work
    if spec.load_agent is None:
        raise ValueError(f"environment {spec.name!r} ships no agent")
    params = dict(params or {})
    unknown = set(params) - set(names)
    if unknown:
        raise ValueError(f"parameters given for explainers not in the comparison: {', '.join(sorted(unknown))}")
    instances: dict[str, Explainer] = {}
    for n, cls in classes.items():
        kwargs = {**spec.explainer_defaults.get(n, {}), **params.get(n, {})}
        if "random_state" in cls._param_names():
            kwargs.setdefault("random_state", seed)  # a comparison is reproducible from its one seed
        try:
            instances[n] = cls(**kwargs)
        except TypeError as exc:
            raise ValueError(f"bad parameters for explainer {n!r}: {exc}") from None
    environment = spec.make_env()
    black_box = spec.load_agent()
    run_dir = Path(out_dir) if out_dir is not None else default_out_dir(spec.name)
    summary = run_explained(environment, black_box, instances, run_dir, episodes=episodes, max_steps=max_steps,
                            seed=seed, fit_episodes=spec.fit_episodes if fit_episodes is None else fit_episodes,
                            env_name=spec.name,
                            agent_name=spec.agent_description or black_box.name, progress=progress, log=log)
    return summary, run_dir
