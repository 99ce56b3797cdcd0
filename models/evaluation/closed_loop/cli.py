"""`vadv2-eval closed-loop`: run the policies on the same seeds, score them, write the report."""

from __future__ import annotations

import json
import logging
import multiprocessing
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

from vadv2_client.errors import PlannerError

from vadv2.contract.config import VADv2Config
from vadv2.contract.manifest import PostSolver, Switching
from vadv2.models.data.highway import LOOP_KEYS, UNSUPPORTED_ENVS, make_env

from .episode import POLICIES, SEED_BASE, LoopSettings, PlannerSource, episode_job, run_episode
from .report import GIF_VIEW, markdown, plot, write_gif
from .scoring import recommend_threshold, signal_quality, summarize, targets

log = logging.getLogger("vadv2.eval")


def _exit_on_sigterm(signum, frame):
    raise SystemExit(128 + signum)


def run(args) -> int:
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    policies = args.policies.split(",")
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        print(f"vadv2-eval: error: unknown policies {unknown}; choose from {list(POLICIES)}", file=sys.stderr)
        return 2
    try:
        env_config = json.loads(args.env_config) if args.env_config else {}
        if not isinstance(env_config, dict):
            raise ValueError("must be a JSON object")
    except ValueError as exc:
        print(f"vadv2-eval: error: --env-config: {exc}", file=sys.stderr)
        return 2
    owned = sorted(set(env_config) & set(LOOP_KEYS))
    if owned:
        # {"duration": 0} scored every policy perfect on no steps; the report said 30 s.
        print(
            f"vadv2-eval: error: --env-config may not set {owned}: the loop sets them from the model "
            "and --duration",
            file=sys.stderr,
        )
        return 2
    thresholds = args.thresholds or []
    if args.url:
        source = PlannerSource(url=args.url)
    else:
        from vadv2.service.settings import default_model_dir

        source = PlannerSource(model_dir=Path(args.model_dir or default_model_dir()))
    if not 0 <= args.gif_episode < args.episodes:
        print(f"vadv2-eval: error: --gif-episode must be below --episodes ({args.episodes})", file=sys.stderr)
        return 2
    try:
        config, rule, post_solver = _model_config(args)
    except (ValueError, OSError) as exc:  # a bad model directory, or no server at --url
        print(f"vadv2-eval: error: {exc}", file=sys.stderr)
        return 2
    threshold = rule.confidence_threshold if args.threshold is None else args.threshold
    conflict_threshold = (
        rule.conflict_threshold if args.conflict_threshold is None else args.conflict_threshold
    )
    refine = post_solver.refine_tolerance if args.refine is None else args.refine
    deterministic = "deterministic" in policies or (args.gif and args.gif_policy == "deterministic")
    if deterministic and not args.baseline:
        print("vadv2-eval: error: the deterministic policy needs --baseline CHECKPOINT", file=sys.stderr)
        return 2
    if deterministic:
        from vadv2.models.checkpoint import load_checkpoint

        try:  # here, once, not in every worker
            load_checkpoint(args.baseline, planner="deterministic")
        except (ValueError, OSError) as exc:
            print(f"vadv2-eval: error: --baseline: {exc}", file=sys.stderr)
            return 2
    scenes = args.env.split(",")
    for scene in scenes:
        if scene in UNSUPPORTED_ENVS:
            print(
                f"vadv2-eval: error: --env {scene} is not supported: {UNSUPPORTED_ENVS[scene]}",
                file=sys.stderr,
            )
            return 2
    if "intersection-v0" in scenes and set(scenes) != {"intersection-v0"}:
        # Creating it changes highway-env's IDM constants for the whole process (the checks below
        # build every env here, and the workers are forked from here): the other scenes' episodes
        # would change with it.
        print("vadv2-eval: error: run --env intersection-v0 on its own", file=sys.stderr)
        return 2
    for scene in dict.fromkeys(scenes):  # here, once, not as a traceback from every worker
        try:
            env = make_env(scene, config, args.duration, env_config)
            env.reset(seed=0)
            env.close()
        except Exception as exc:  # gymnasium and highway-env raise their own kinds for a bad id or config
            print(
                f"vadv2-eval: error: --env {scene} with --env-config {args.env_config or '{}'}: "
                f"{type(exc).__name__}: {str(exc)[:300]}",
                file=sys.stderr,
            )
            return 2
    settings = LoopSettings(
        args.duration,
        env_config,
        source,
        args.baseline,
        args.threads,
        args.plan_hz,
        args.consistency,
        conflict_threshold,
        refine,
    )
    base = SEED_BASE[args.split] if args.seed is None else args.seed
    seeds = [(scenes[i % len(scenes)], base + i) for i in range(args.episodes)]
    named = list(dict.fromkeys(["expert", *policies]))  # the expert is every route's reference
    runs = [(p, threshold) for p in named]
    runs += [("vadv2-switch", t) for t in thresholds if t != threshold or "vadv2-switch" not in policies]
    jobs = [(p, t, scene, seed, settings, config.to_dict()) for p, t in runs for scene, seed in seeds]
    log.info("%d episodes (%d seeds x %d runs) on %d workers", len(jobs), len(seeds), len(runs), args.workers)
    start = time.time()
    results = []
    try:
        if args.workers <= 1:
            for i, job in enumerate(jobs, 1):
                results.append(episode_job(job))
                _progress(i, len(jobs), results[-1], start)
        else:
            pool = ProcessPoolExecutor(args.workers)
            try:
                for i, res in enumerate(pool.map(episode_job, jobs), 1):
                    results.append(res)
                    _progress(i, len(jobs), res, start)
            except BaseException:
                # SIGTERM or Ctrl-C: queued episodes are dropped and running ones stopped now,
                # not after the whole queue drained.
                pool.shutdown(wait=False, cancel_futures=True)
                for child in multiprocessing.active_children():
                    child.terminate()
                raise
            pool.shutdown()
    # PlannerError: the server at --url refused a request or went away.
    except (ValueError, OSError, PlannerError) as exc:
        print(f"vadv2-eval: error: {exc}", file=sys.stderr)
        return 2
    # Per-episode records are large: beside the summary, for analysis, not for the model folder.
    # Written before anything is scored, so that a run of an hour is never lost to the scoring.
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".episodes.json").write_text(json.dumps(results) + "\n")
    reference = {(e["scene"], e["seed"]): e["progress_m"] for e in results if e["policy"] == "expert"}
    by_run: dict[tuple[str, float], list[dict]] = {}
    for e in results:
        by_run.setdefault((e["policy"], e["threshold"]), []).append(e)
    report = {
        "split": args.split,
        "seed_base": base,
        "episodes_per_policy": args.episodes,
        "scenes": scenes,
        "env_config": env_config,
        "duration_s": args.duration,
        "plan_hz": args.plan_hz,
        "consistency_weight": args.consistency,
        "refine_tolerance": refine,
        "conflict_threshold": conflict_threshold,
        "planner": str(source),
        "baseline": args.baseline,
        "threshold": threshold,
        "wall_s": round(time.time() - start, 1),
        "policies": {p: summarize(by_run[(p, threshold)], reference) for p in named},
    }
    if thresholds:
        study = sorted(set(thresholds) | ({threshold} if "vadv2-switch" in policies else set()))
        report["threshold_study"] = [
            {"threshold": t, **summarize(by_run[("vadv2-switch", t)], reference)} for t in study
        ]
        report["recommended_threshold"] = recommend_threshold(report["threshold_study"])
    if "vadv2" in named:
        report["switching_signal"] = signal_quality(by_run[("vadv2", threshold)], threshold)
    report["targets"] = targets(report["policies"])
    if args.url and (shadow := _shadow_summary(args.url)) is not None:
        report["shadow"] = shadow
    if args.gif:
        recorder: list = []
        scene, seed = seeds[args.gif_episode]
        run_episode(args.gif_policy, threshold, scene, seed, settings_for_gif(settings), config, recorder)
        write_gif(Path(args.gif), recorder, f"{args.gif_policy} {scene} seed {seed}")
    out.write_text(json.dumps(report, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(report))
    plot(out.with_suffix(".png"), report)
    print(markdown(report))
    log.info(
        "wrote %s (+ .episodes.json, .md, .png) in %.0f s; targets %s",
        out,
        time.time() - start,
        report["targets"],
    )
    return 0


def settings_for_gif(settings: LoopSettings) -> LoopSettings:
    return replace(settings, env_config={**settings.env_config, **GIF_VIEW})


def _model_config(args) -> tuple[VADv2Config, Switching, PostSolver]:
    """The sensor layout the planner expects, the switching rule it is served with and its
    post-solver, from the model it will call."""
    if args.url:
        from vadv2_client import PlannerClient

        try:
            with PlannerClient(args.url) as client:
                info = client.model_info()
            # A server from before the post-solver was recorded refines only when asked.
            post_solver = PostSolver(**info.get("post_solver", {}))
            return VADv2Config.from_dict(info["config"]), Switching(**info["switching"]), post_solver
        except Exception as exc:  # the network boundary: refused, timed out, not a vadv2-serve
            raise ValueError(f"{args.url}: {exc}") from None
    from vadv2.contract.manifest import Manifest, ManifestError
    from vadv2.service.pipeline import switching
    from vadv2.service.settings import Settings, default_model_dir

    model_dir = Path(args.model_dir or default_model_dir())
    try:
        manifest = Manifest.load(model_dir, verify=False)
    except ManifestError as exc:
        raise ValueError(str(exc)) from None
    # The in-process service reads the same VADV2_* settings as a server would.
    return manifest.config, switching(manifest.switching, Settings(model_dir=model_dir)), manifest.post_solver


def _shadow_summary(url: str) -> dict | None:
    """The server's shadow version against its primary (GET /v2/models/{name}/shadow), or None
    where it has no shadow version."""
    from vadv2_client import PlannerClient

    try:
        with PlannerClient(url) as client:
            return client.shadow_summary(model=client.model_info()["name"])
    except Exception as exc:  # the network boundary: the episodes' report is still worth writing
        if not (isinstance(exc, PlannerError) and exc.status == 404):  # 404: no shadow version
            log.warning("%s: no shadow figures: %s", url, exc)
        return None


def _progress(i: int, n: int, e: dict, start: float) -> None:
    log.info(
        "[%d/%d] %s t=%.2f %s seed %d: %s, %.0f m, fallback %d/%d (%.0f s)",
        i,
        n,
        e["policy"],
        e["threshold"],
        e["scene"],
        e["seed"],
        "CRASH" if e["crashed"] else "ok",
        e["progress_m"],
        e["fallback_steps"],
        e["planning_steps"],
        time.time() - start,
    )
