"""Scale-out on Ray Serve: the same FastAPI app (`create_app`, through `cli.app_factory`) in N
replicas behind Ray's HTTP proxy. Each replica builds its own app at start-up, so the lifespan
creates its engine and batcher exactly as under uvicorn; there is no second copy of the serving
logic here, only the deployment options.

    serve run vadv2.service.ray_serve:app_builder num_replicas=2
    serve run vadv2.service.ray_serve:app_builder min_replicas=1 max_replicas=4 threads=1

Arguments (all optional, `key=value` on the `serve run` line or `args:` in a Serve config):
    num_replicas                  fixed replica count (default 1), or
    min_replicas / max_replicas   autoscaling on ongoing requests per replica
    target_ongoing_requests       autoscaling target per replica (default 2)
    max_ongoing_requests          requests a replica holds at once (default 8); beyond it Ray queues
    max_queued_requests           Ray's queue bound (default 32): past it the proxy answers 503
    num_cpus                      CPUs reserved per replica (default: the threads setting, else 1)
    any Settings field            e.g. threads=1, max_batch_size=1, model_dir=/models/vadv2/7:
                                  passed to each replica as VADV2_<FIELD>, validated at start-up

Batching stays ours (`max_batch_size`, default 1), not Ray's @serve.batch: on CPU a batch of 8
costs more per sample than 8 single runs (exporter benchmark), and our batcher already bounds its
queue and answers 429 with Retry-After before Ray's queue would answer 503.
"""

from __future__ import annotations

from ray import serve
from ray.serve import Application

from .cli import app_factory
from .settings import Settings

DEPLOYMENT_KEYS = {
    "num_replicas",
    "min_replicas",
    "max_replicas",
    "target_ongoing_requests",
    "max_ongoing_requests",
    "max_queued_requests",
    "num_cpus",
}


def deployment_options(args: dict) -> tuple[dict, dict[str, str]]:
    """`serve run` arguments -> (Ray deployment options, VADV2_* environment for the replicas).
    Unknown keys are refused here, before any replica starts."""
    unknown = set(args) - DEPLOYMENT_KEYS - set(Settings.model_fields)
    if unknown:
        raise ValueError(
            f"unknown arguments {sorted(unknown)}: expected deployment options {sorted(DEPLOYMENT_KEYS)} "
            "or service settings (vadv2-serve --help)"
        )
    # gRPC off unless asked for: every replica would bind the same port (Ray Serve has its own proxy).
    env = {"VADV2_ALLOW_GRPC": "false"}
    env.update({f"VADV2_{k.upper()}": str(v) for k, v in args.items() if k in Settings.model_fields})
    Settings(**{k: v for k, v in args.items() if k in Settings.model_fields})  # fail now, with one message
    threads = int(args.get("threads", 0) or 0)
    options: dict = {
        "max_ongoing_requests": int(args.get("max_ongoing_requests", 8)),
        "max_queued_requests": int(args.get("max_queued_requests", 32)),
        # A replica counts as started only once the app's lifespan (engine load and warm-up) has
        # run, so Ray routes nothing to a cold replica.
        "ray_actor_options": {
            "num_cpus": float(args.get("num_cpus", threads or 1)),
            "runtime_env": {"env_vars": env},
        },
    }
    if "min_replicas" in args or "max_replicas" in args:
        options["autoscaling_config"] = {
            "min_replicas": int(args.get("min_replicas", 1)),
            "max_replicas": int(args.get("max_replicas", 4)),
            "target_ongoing_requests": float(args.get("target_ongoing_requests", 2)),
        }
    else:
        options["num_replicas"] = int(args.get("num_replicas", 1))
    return options, env


VADv2Deployment = serve.deployment(name="vadv2")(serve.ingress(app_factory)())


def app_builder(args: dict) -> Application:
    """The Serve application: `serve run vadv2.service.ray_serve:app_builder key=value ...`."""
    options, _ = deployment_options(dict(args))
    return VADv2Deployment.options(**options).bind()
