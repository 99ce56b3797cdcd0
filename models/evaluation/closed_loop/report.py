"""The closed-loop report: markdown table, plot, and the GIF of one episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from vadv2_client import Plan

from .control import plan_to_world
from .scoring import MAX_FALLBACK, SIGNALS

GIF_VIEW = {"screen_width": 720, "screen_height": 160, "scaling": 4.5, "centering_position": [0.2, 0.5]}


def snapshot_frame(env, ego, plan: Plan | None, latency_ms: float, dt: float) -> dict:
    """The rendered frame and the plan's ranked trajectories in its pixels, for the GIF."""
    frame = env.render()
    surface = env.unwrapped.viewer.sim_surface
    lines = []
    if plan is not None:
        for traj, p in zip(plan.trajectories, plan.probabilities, strict=True):
            world = plan_to_world(traj, ego.position, ego.heading, dt)[:, 1:]
            lines.append(([surface.pos2pix(x, y) for x, y in world], float(p)))
    return {"frame": frame, "lines": lines, "t": ego.clock, "plan": plan, "latency_ms": latency_ms}


def write_gif(path: Path, snapshots: list[dict], title: str) -> None:
    from PIL import Image, ImageDraw

    images = []
    for snap in snapshots:
        img = Image.fromarray(snap["frame"]).convert("RGB")
        draw = ImageDraw.Draw(img)
        plan = snap["plan"]
        top = max((p for _, p in snap["lines"]), default=1.0)
        for rank, (pix, p) in reversed(list(enumerate(snap["lines"]))):
            shade = int(255 * (1 - p / top)) if top > 0 else 255
            colour, width = ((230, 30, 30), 3) if rank == 0 else ((shade, shade, 255), 2)
            draw.line(pix, fill=colour, width=width)
        if plan is None:
            label = "expert warm-up (sensor history filling)"
        else:
            who = "learned" if plan.use_learned else "rule-based (fallback)"
            label = f"top-1 p={plan.confidence.top1:.2f}  {who}  planner {snap['latency_ms']:.0f} ms"
        draw.rectangle([0, 0, img.width, 14], fill=(0, 0, 0))
        draw.text((4, 1), f"{title}  t={snap['t']:4.1f}s  {label}", fill=(255, 255, 255))
        images.append(img.quantize(colors=64))
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=250, loop=0, optimize=True)


ROWS = (
    ("collision_rate", "collisions / episode", "{:.1%}"),
    ("collisions_per_km", "collisions / km", "{:.3f}"),
    ("offroad_rate", "off-road episodes", "{:.1%}"),
    ("offroad_events_per_km", "off-road excursions / km", "{:.3f}"),
    ("progress_m", "progress (m)", "{:.0f}"),
    ("route_completion", "RC", "{:.3f}"),
    ("infraction_score", "IS", "{:.3f}"),
    ("driving_score", "DS", "{:.3f}"),
    ("mean_abs_jerk", "mean abs jerk (m/s^3)", "{:.2f}"),
    ("mean_abs_lat_accel", "mean abs lat. acc (m/s^2)", "{:.3f}"),
    ("p95_abs_lat_accel", "p95 abs lat. acc (m/s^2)", "{:.2f}"),
    ("comfort", "comfort (nuPlan bounds)", "{:.1%}"),
    ("fallback_rate", "fallback rate", "{:.1%}"),
    ("latency_ms_p50", "planner latency p50 (ms)", "{:.0f}"),
)

SHADOW_COLUMNS = (
    ("top1_agreement", "top-1 agreement", "{:.1%}"),
    ("top5_overlap", "top-5 overlap", "{:.3f}"),
    ("mean_abs_top1_p_delta", "mean abs delta top-1 p", "{:.4f}"),
    ("decision_flip_rate", "decision flips", "{:.1%}"),
    ("mean_top1_distance_m", "mean top-1 distance (m)", "{:.3f}"),
    ("latency_p50_ms", "shadow latency p50 (ms)", "{:.1f}"),
    ("latency_p99_ms", "shadow latency p99 (ms)", "{:.1f}"),
)


def switch_rule(report: dict) -> str:
    """vadv2-switch's rule as run: the top-1 threshold, and the conflict threshold where it can act
    (older reports have none)."""
    rule = f"threshold {report['threshold']:g}"
    conflict = report.get("conflict_threshold", 1.0)
    return rule if conflict >= 1.0 else f"{rule}, conflict > {conflict:g}"


def markdown(report: dict) -> str:
    def fmt(m, k, f):
        v = m[k]
        if v is None:
            return "-"
        ci = m.get(f"{k}_ci95")  # rates carry their 95 % interval
        return f.format(v) + (f" [{ci[0]:.0%}, {ci[1]:.0%}]" if ci else "")

    pols = report["policies"]
    options = [f"Planning at {report.get('plan_hz', 2)} Hz"]
    if report.get("consistency_weight"):
        options.append(f"consistency weight {report['consistency_weight']:g} per metre")
    if report.get("refine_tolerance"):
        options.append(f"the post-solver's refined plans driven (tolerance {report['refine_tolerance']:g} m)")
    lines = [
        ", ".join(options) + ".",
        "",
        "| policy | episodes | " + " | ".join(label for _, label, _ in ROWS) + " |",
        "| --- | --- |" + " --- |" * len(ROWS),
    ]
    for name, m in pols.items():
        label = f"{name} ({switch_rule(report)})" if name == "vadv2-switch" else name
        lines.append(f"| {label} | {m['episodes']} | " + " | ".join(fmt(m, k, f) for k, _, f in ROWS) + " |")
    quality = report.get("switching_signal")
    if quality:
        lines += [
            "",
            f"Switching signal (VADv2 top-1 alone, {quality['steps']} planning steps, "
            f"{quality['steps_before_incident']} within {quality['horizon_s']:g} s of a collision or an excursion):",
            "",
            "| signal | AUROC | fallback on clean episodes at 80 % recall |",
            "| --- | --- | --- |",
        ]
        for name in SIGNALS:
            row = quality.get(name)
            if row is None:  # a report from before the signal existed
                continue
            cells = [
                "-" if row[k] is None else f.format(row[k])
                for k, f in (("auroc", "{:.3f}"), ("clean_fallback_at_80pct_recall", "{:.1%}"))
            ]
            lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
        clean = quality["clean_fallback_at_threshold"]
        if clean is not None:
            lines += [
                "",
                f"Top-1 below {report['threshold']:g} on clean episodes: {clean:.1%} of their steps",
            ]
    if report.get("threshold_study"):
        lines += [
            "",
            "Threshold study (vadv2-switch):",
            "",
            "| threshold | collision rate | fallback rate | progress (m) | DS |",
            "| --- | --- | --- | --- | --- |",
        ]
        for row in report["threshold_study"]:
            lines.append(
                f"| {row['threshold']:.3f} | {row['collision_rate']:.1%} | {row['fallback_rate']:.1%} | "
                f"{row['progress_m']:.0f} | {row['driving_score']:.3f} |"
            )
        rec = report.get("recommended_threshold")
        lines += [
            "",
            f"Fewest collisions at <= {MAX_FALLBACK:.0%} fallback: threshold {'none' if rec is None else rec}",
        ]
    shadow = report.get("shadow")
    if shadow:
        dropped = ", ".join(f"{reason} {n}" for reason, n in sorted(shadow["dropped"].items())) or "none"
        cells = ["-" if shadow[k] is None else f.format(shadow[k]) for k, _, f in SHADOW_COLUMNS]
        lines += [
            "",
            f"Shadow version {shadow['shadow_version']} against primary {shadow['primary_version']} "
            f"(model {shadow['model_name']}, on all the server's traffic since the pair was set): "
            f"{shadow['compared']} requests compared, {shadow['failed']} failed, dropped: {dropped}",
            "",
            "| " + " | ".join(label for _, label, _ in SHADOW_COLUMNS) + " |",
            "|" + " --- |" * len(SHADOW_COLUMNS),
            "| " + " | ".join(cells) + " |",
        ]
    return "\n".join(lines) + "\n"


def plot(path: Path, report: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    study = report.get("threshold_study") or []
    fig, axes = plt.subplots(1, 2 if study else 1, figsize=(11 if study else 6, 3.6), squeeze=False)
    ax = axes[0, 0]
    names = list(report["policies"])
    x = np.arange(len(names))
    ax.bar(x - 0.2, [report["policies"][n]["driving_score"] for n in names], 0.4, label="driving score")
    ax.bar(x + 0.2, [report["policies"][n]["collision_rate"] for n in names], 0.4, label="collision rate")
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    ax.set_title(
        f"closed loop, {report['episodes_per_policy']} {report['split']} episodes per policy", fontsize=9
    )
    if study:
        ax = axes[0, 1]
        th = [r["threshold"] for r in study]
        ax.plot(th, [r["collision_rate"] for r in study], "o-", label="collision rate")
        ax.plot(th, [r["fallback_rate"] for r in study], "s-", label="fallback rate")
        ax.plot(th, [r["driving_score"] for r in study], "^-", label="driving score")
        ax.set_xlabel("confidence threshold (top-1 probability)")
        ax.set_title("rule/learned switching", fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
