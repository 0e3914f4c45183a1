"""The review written out: ``review.md`` with its figures, and ``review.json`` with the same numbers.

Figures (matplotlib's Agg canvas, no window): ``top_view.png`` the planned and flown paths from
above, the flown one coloured by its worst visibility margin; ``margins.png`` the visibility
margins over time, losses shaded; ``tracking.png`` the distance and yaw error from the plan,
losses shaded (with a plan only).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely

from visplan import geometry
from visplan.atomic import save_figure, write_atomic
from visplan.compare import _fill, occluded_geometry
from visplan.review.check import LEVEL_MARGINS, SAFETY, VISIBILITY, Breach, FlightReview
from visplan.review.logs import CameraFrame

CONSTRAINT_WORDS = {
    "fov_h": "out of the horizontal FoV (camera tilted with the body)",
    "fov_v": "out of the vertical FoV (camera tilted with the body)",
    "front": "behind the camera (tilted with the body)",
    "fov_h_level": "out of the horizontal FoV (level camera)",
    "fov_v_level": "out of the vertical FoV (level camera)",
    "front_level": "behind the camera (level camera)",
    "occlusion": "hidden by an obstacle",
    "collision": "closer to an obstacle than the vehicle radius",
    "standoff": "inside a PoI's stand-off disc",
    "workspace": "outside the workspace",
}


def worst_visibility(review: FlightReview) -> np.ndarray:
    """``(M,)`` the worst visibility margin of each state checked (``-inf`` watching nothing)."""
    shown = [review.margins[name] for name in VISIBILITY if name in review.margins]
    return np.max(np.stack(shown), axis=0)


def nearest_frame(frames: Sequence[CameraFrame], t_log_s: float) -> CameraFrame | None:
    if not frames:
        return None
    times = np.array([f.t_s for f in frames])
    return frames[int(np.argmin(np.abs(times - t_log_s)))]


def frame_tags(frame: CameraFrame) -> list[int] | None:
    """Ids of the AprilTags the detector finds in a camera frame (``None``: unreadable image)."""
    import cv2

    from visplan.crosscheck import detect_tags, tag_detector

    grey = cv2.imread(str(frame.path), cv2.IMREAD_GRAYSCALE)
    return None if grey is None else sorted(detect_tags(tag_detector(), grey))


def _breach_json(b: Breach) -> dict:
    return {"constraint": b.constraint, "poi": b.poi, "start_s": b.start_s, "end_s": b.end_s,
            "length_s": b.length_s, "worst_margin_m": b.worst_margin_m, "worst_s": b.worst_s, "ongoing": b.ongoing}


def review_json(review: FlightReview) -> dict:
    """The review's numbers: what ``review.json`` holds."""
    flown, alignment = review.flown, review.alignment
    return {
        "format": "visplan-review", "version": 1,
        "scenario": review.scenario.name,
        "log": {"source": flown.log.source, "frame_id": flown.log.frame_id, "samples": len(flown.t_s),
                "sample_s": flown.log.sample_s, "attitude": review.attitude},
        "frame": {"offset_m": list(flown.frame.offset_m), "yaw_rad": flown.frame.yaw_rad,
                  "world_frame": flown.frame.world_frame},
        "time_zero": {"log_s": flown.time_zero_log_s, "how": flown.time_zero_how},
        "checked": {"from_s": float(review.t_s[0]), "to_s": float(review.t_s[-1]), "samples": len(review.t_s),
                    "how": review.window_how},
        "alignment": None if alignment is None else {"plan_start_s": alignment.plan_start_s, "how": alignment.how,
                                                     "rms_m": alignment.rms_m},
        "tracking": review.tracking,
        "worst_margins": review.worst_margins,
        "in_view": review.in_view,
        "losses": [_breach_json(b) for b in review.losses],
        "violations": [_breach_json(b) for b in review.violations],
    }


def _plot_top_view(review: FlightReview, path: Path) -> Path:
    from matplotlib.collections import LineCollection
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    scn = review.scenario
    fig = Figure(figsize=(6.8, 6.0), layout="constrained")
    ax = fig.add_subplot()
    (x0, y0, _), (x1, y1, _) = scn.workspace.min, scn.workspace.max
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="black", lw=1.0)
    _fill(ax, occluded_geometry(scn, scn.poi_ids), facecolor="tab:brown", alpha=0.2, edgecolor="none",
          label="occluded region")
    _fill(ax, shapely.union_all(geometry.obstacle_polygons(scn.obstacles)), facecolor="0.55", edgecolor="0.2",
          label="obstacles")
    for poi in scn.pois:
        ax.plot(*poi.position[:2], marker="*", ms=14, color="gold", mec="black", ls="none")
        ax.annotate(poi.id, poi.position[:2], textcoords="offset points", xytext=(6, 6), fontsize=8)
        ax.add_patch(Circle(poi.position[:2], scn.standoff, fill=False, ls=":", color="0.3"))
    if review.plan_path is not None:
        ax.plot(review.plan_path[:, 0], review.plan_path[:, 1], color="0.35", ls="--", lw=1.2, label="plan (fitted)")
    margin = worst_visibility(review)
    finite = np.where(np.isfinite(margin), margin, np.nan)
    span = float(np.nanmax(np.abs(finite))) if np.isfinite(finite).any() else 1.0
    xy = review.state[:, :2]
    segments = np.stack([xy[:-1], xy[1:]], axis=1)
    lines = LineCollection(list(segments), cmap="RdYlGn_r", norm=TwoSlopeNorm(0.0, -span or -1.0, span or 1.0), lw=2.2)
    lines.set_array(np.fmax(finite[:-1], finite[1:]))
    ax.add_collection(lines)
    fig.colorbar(lines, ax=ax, label="worst visibility margin [m] (> 0: PoI lost)")
    for b in review.losses:
        k = int(np.searchsorted(review.t_s, b.start_s))
        ax.plot(*review.state[k, :2], marker="x", ms=9, mew=2.0, color="tab:red", ls="none")
    ax.plot(*review.state[0, :2], marker="o", ms=6, color="black", ls="none", label="flown: first state checked")
    ax.set_aspect("equal")
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 0.2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{scn.name}: flown path by visibility margin (x: a loss starts)")
    ax.legend(loc="best", fontsize=8)
    save_figure(fig, path)
    return path


def _plot_margins(review: FlightReview, path: Path) -> Path:
    from matplotlib.figure import Figure

    shown = [name for name in (*VISIBILITY, *SAFETY) if name in review.margins
             and np.isfinite(review.margins[name]).any()]
    fig = Figure(figsize=(7.5, 1.4 + 1.2 * len(shown)), layout="constrained")
    axes = np.atleast_1d(fig.subplots(len(shown), 1, sharex=True))
    for ax, name in zip(axes, shown):
        values = review.margins[name]
        ax.plot(review.t_s, np.where(np.isfinite(values), values, np.nan), lw=1.1,
                color="tab:orange" if name in LEVEL_MARGINS else "tab:blue")
        ax.axhline(0.0, color="black", lw=0.8)
        for b in (*review.losses, *review.violations):
            if b.constraint == name:
                ax.axvspan(b.start_s, max(b.end_s, b.start_s + review.flown.log.sample_s), color="tab:red", alpha=0.25)
        ax.set_ylabel(f"{name} [m]", fontsize=8)
    axes[-1].set_xlabel("t [s] from time zero")
    axes[0].set_title(f"{review.scenario.name}: margins on the flown states (> 0 violated; shaded: breaches)")
    save_figure(fig, path)
    return path


def _plot_tracking(review: FlightReview, path: Path) -> Path | None:
    error, yaw = review.tracking_error_m, review.yaw_error_rad
    if error is None or yaw is None:
        return None
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 4.0), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(review.t_s, 100.0 * error, color="tab:blue", lw=1.1)
    top.set_ylabel("position error [cm]")
    bottom.plot(review.t_s, np.degrees(yaw), color="tab:purple", lw=1.1)
    bottom.set_ylabel("yaw error [deg]")
    bottom.set_xlabel("t [s] from time zero")
    for b in review.losses:
        for ax in (top, bottom):
            ax.axvspan(b.start_s, max(b.end_s, b.start_s + review.flown.log.sample_s), color="tab:red", alpha=0.15)
    top.set_title(f"{review.scenario.name}: flown against the plan's fitted flight (time-aligned; shaded: losses)")
    save_figure(fig, path)
    return path


def _breach_row(b: Breach, frame: str) -> str:
    end = f"{b.length_s:.2f}" + (" (to the end)" if b.ongoing else "")
    return (f"| {b.poi or '-'} | `{b.constraint}`: {CONSTRAINT_WORDS[b.constraint]} | {b.start_s:.3f} | {end} | "
            f"{b.worst_margin_m:+.3f} at {b.worst_s:.2f} s |{frame}")


def _frame_cell(review: FlightReview, b: Breach, out: Path) -> str:
    frame = nearest_frame(review.flown.log.camera_frames, b.start_s + review.flown.time_zero_log_s)
    if frame is None:
        return ""
    tags = frame_tags(frame)
    poi_tag = review.scenario.poi(b.poi).tag_id if b.poi is not None else None
    seen = "unreadable" if tags is None else ("no tag" if not tags else "tags " + ", ".join(map(str, tags)))
    mark = "" if tags is None or poi_tag is None else (" (its tag seen)" if poi_tag in tags else " (its tag not seen)")
    at_s = frame.t_s - review.flown.time_zero_log_s
    return f" [{frame.path.name}]({os.path.relpath(frame.path, out)}) at {at_s:.2f} s: {seen}{mark} |"


def review_markdown(review: FlightReview, out: Path, figures: Sequence[Path]) -> str:
    """``review.md``: what was read and how it was aligned, the verdict, every loss and other
    breach, the tracking error and the figures."""
    data = review_json(review)
    log, alignment = review.flown.log, review.alignment
    frame = review.flown.frame
    lines = [f"# Flight review: {review.scenario.name}", "",
             f"- Log: {log.source}, {len(log.t_s)} samples, one every {1000.0 * log.sample_s:.1f} ms (median); "
             + ("attitude logged: the camera is checked level and tilted with the body."
                if review.attitude else "no attitude logged: the camera is checked level only."),
             f"- Frame: the log's {repr(log.frame_id) if log.frame_id else 'unstated frame'} mapped to the scenario's "
             f"by offset ({', '.join(f'{v:g}' for v in frame.offset_m)}) m and yaw {np.degrees(frame.yaw_rad):g} deg.",
             f"- Time zero: {review.flown.time_zero_how}. Times below are seconds from it.",
             f"- Checked: {len(review.t_s)} states from {review.t_s[0]:.3f} s to {review.t_s[-1]:.3f} s "
             f"({review.window_how})."]
    if alignment is not None:
        lines.append(f"- Plan: its fitted flight (the export's fit) starts at {alignment.plan_start_s:.3f} s "
                     f"({alignment.how}); rms distance there {100.0 * alignment.rms_m:.1f} cm.")
    lines += ["", "## Verdict", ""]
    if review.in_view:
        lines.append("Every watched PoI stayed in view on every state checked.")
    else:
        lost = sorted({b.poi for b in review.losses if b.poi})
        lines.append(f"{len(review.losses)} visibility loss(es), of {', '.join(lost)}.")
    with_frames = bool(log.camera_frames)
    head = "| PoI | constraint | start [s] | length [s] | worst margin [m] |" + (" camera frame at the start |"
                                                                              if with_frames else "")
    rule = "|---|---|---|---|---|" + ("---|" if with_frames else "")
    if review.losses:
        lines += ["", "## Visibility losses", "", head, rule]
        lines += [_breach_row(b, _frame_cell(review, b, out) if with_frames else "") for b in review.losses]
    if review.violations:
        lines += ["", "## Other constraints broken", "", head.replace("PoI", "-"), rule]
        lines += [_breach_row(b, _frame_cell(review, b, out) if with_frames else "") for b in review.violations]
    lines += ["", "## Worst margins on the states checked", "", "| constraint | worst [m] |", "|---|---|"]
    lines += [f"| `{name}` | {value:+.4f} |" for name, value in data["worst_margins"].items()]
    if review.tracking:
        tr = review.tracking
        lines += ["", "## Tracking error against the plan", "",
                  f"Position: max {100 * tr['max_m']:.1f} cm, p95 {100 * tr['p95_m']:.1f} cm, rms "
                  f"{100 * tr['rms_m']:.1f} cm; yaw: max {tr['yaw_max_deg']:.2f} deg, p95 {tr['yaw_p95_deg']:.2f} deg."]
    lines += ["", "## Figures", ""]
    lines += [f"![{p.stem}]({p.name})" for p in figures]
    return "\n".join(lines) + "\n"


def write_review(review: FlightReview, out_dir: str | os.PathLike[str]) -> Path:
    """Write ``review.md``, ``review.json`` and the figures into ``out_dir`` (an existing
    folder); returns the markdown's path."""
    out = Path(out_dir)
    figures = [_plot_top_view(review, out / "top_view.png"), _plot_margins(review, out / "margins.png")]
    tracking = _plot_tracking(review, out / "tracking.png")
    if tracking is not None:
        figures.append(tracking)
    write_atomic(out / "review.json", json.dumps(review_json(review), indent=1) + "\n")
    return write_atomic(out / "review.md", review_markdown(review, out, figures))


def format_summary(review: FlightReview) -> str:
    """What ``visplan review`` prints: the verdict, one line per loss, the tracking error."""
    lines = []
    for b in review.losses:
        lines.append(f"lost {b.poi} at {b.start_s:.3f} s for {b.length_s:.2f} s{' (to the end)' if b.ongoing else ''}: "
                     f"{b.constraint} ({CONSTRAINT_WORDS[b.constraint]}), worst {b.worst_margin_m:+.3f} m")
    for b in review.violations:
        lines.append(f"broke {b.constraint} at {b.start_s:.3f} s for {b.length_s:.2f} s: worst {b.worst_margin_m:+.3f} m")
    if review.tracking:
        tr = review.tracking
        lines.append(f"tracking error against the plan: max {100 * tr['max_m']:.1f} cm, rms {100 * tr['rms_m']:.1f} cm")
    lines.append("every watched PoI stayed in view" if review.in_view
                 else f"{len(review.losses)} visibility loss(es) on {len(review.t_s)} states checked")
    return "\n".join(lines)
