"""Figures of the crosswalk study. matplotlib is imported only when a figure is drawn."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from sparc._io import atomic_write_bytes

__all__ = ["pyplot", "save_figure", "plot_scenario_map", "plot_score_histograms", "plot_prediction_vs_speed",
           "plot_collision_vs_alpha", "plot_training", "animate_episodes", "plot_shadow_clip", "write_study_figures"]


def pyplot():
    """matplotlib's pyplot on the Agg backend (no screen needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path) -> Path:
    """Write ``fig`` to ``path`` as PNG, atomically, and close it."""

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    pyplot().close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _draw_road(ax, scenario):
    from matplotlib.patches import Rectangle

    ax.add_patch(Rectangle((0, 0), scenario.road_length, scenario.road_width, color="0.85", zorder=0))
    half = scenario.crosswalk_width / 2
    for y in np.arange(0.5, scenario.road_width, 1.5):
        ax.add_patch(Rectangle((scenario.crosswalk_centre - half, y), scenario.crosswalk_width, 0.75,
                               color="white", zorder=1))
    ax.axhline(scenario.lane_y, color="0.6", ls="--", lw=0.8, zorder=1)
    ax.set_xlim(0, scenario.road_length)
    ax.set_ylim(0, scenario.road_width)
    ax.set_aspect("equal")
    ax.set_xlabel("along the road (m)")
    ax.set_ylabel("across the road (m)")


def plot_scenario_map(scenario, runs: dict, path, episodes: int = 12):
    """Paper Fig. 3: the road, the crosswalk and sample pedestrian paths under each controller in ``runs``."""
    plt = pyplot()
    from matplotlib.patches import Circle

    fig, axes = plt.subplots(len(runs), 1, figsize=(9, 3.2 * len(runs)), squeeze=False)
    for ax, (name, sim) in zip(axes[:, 0], runs.items()):
        _draw_road(ax, scenario)
        tr, coll = sim.trajectories, sim.summary.collided
        for k in range(min(episodes, len(tr))):
            ped = tr.agent_position[k, :, 0]
            ax.plot(ped[:, 0], ped[:, 1], color="tab:red" if coll[k] else "tab:blue", lw=0.8, alpha=0.8)
        ax.add_patch(Circle((2 * scenario.d_safe, scenario.lane_y), scenario.d_safe, fill=False, color="red", lw=1.2))
        ax.annotate("vehicle start, collision volume d_safe", (3 * scenario.d_safe, scenario.lane_y + 0.6), fontsize=8)
        ax.set_title(f"{name}: pedestrian paths (red: collision)")
    return save_figure(fig, path)


def plot_score_histograms(calibrator, alphas, path):
    """Paper Fig. 4: calibration scores per coordinate with the conformal quantiles marked."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    scores = calibrator.scores if calibrator.scores.ndim == 2 else calibrator.scores[:, None] * calibrator.scales
    for j, (ax, label) in enumerate(zip(axes, ("parallel dY_par/dt", "perpendicular dY_perp/dt"))):
        ax.hist(scores[:, j], bins=40, color="tab:blue", alpha=0.7)
        for a, c in zip(alphas, ("tab:red", "tab:orange", "tab:green", "tab:purple")):
            r = calibrator.radius(a)[j]
            ax.axvline(r, color=c, label=f"R(alpha={a:g}) = {r:.2f} m/s")
        ax.set_xlabel(f"score: sup over the trajectory of |error| in {label} (m/s)")
        ax.set_ylabel("calibration trajectories")
        ax.legend(fontsize=8)
    fig.suptitle(f"Nonconformity scores on D_cal ({calibrator.n} trajectories, {calibrator.score} score)")
    return save_figure(fig, path)


def plot_prediction_vs_speed(predictor, scenario, calibrators: dict, alpha: float, path, *, gap: float = 6.0):
    """Paper Fig. 5: predicted velocity and region against vehicle speed, with the noise-free ``phi``.

    The pedestrian stands at the crosswalk's centre, 3 m before the lane; the vehicle is ``gap``
    metres before it and has driven at the plotted speed; the history is the noise-free past.
    """
    from sparc.prediction import joint_state

    plt = pyplot()
    agent = scenario.agent
    speeds = np.linspace(scenario.speed_min, scenario.speed_max, 61)
    b, h, dt = len(speeds), predictor.history, scenario.dt
    y_now = np.tile([[scenario.crosswalk_centre, scenario.lane_y - 3.0]], (b, 1))[:, None, :]
    p_now = np.stack([np.full(b, scenario.crosswalk_centre - gap), np.full(b, scenario.lane_y)], axis=-1)
    v = np.stack([speeds, np.zeros(b)], axis=-1)
    phi = agent.mean_velocity(p_now, v, y_now)
    steps_back = np.arange(h - 1, -1, -1)
    window = np.stack([joint_state(p_now - k * dt * v, v, y_now - k * dt * phi) for k in steps_back], axis=1)
    pred = predictor.predict(window.astype(np.float32))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for j, (ax, label) in enumerate(zip(axes, ("parallel", "perpendicular"))):
        ax.plot(speeds, phi[:, 0, j], "k--", label="noise-free phi (truth)")
        ax.plot(speeds, pred[:, 0, j], color="tab:blue", label="MLP prediction")
        for (name, cal), c in zip(calibrators.items(), ("tab:orange", "tab:green")):
            r = cal.radius(alpha)[j]
            ax.fill_between(speeds, pred[:, 0, j] - r, pred[:, 0, j] + r, color=c, alpha=0.2,
                            label=f"{name} region, alpha={alpha:g}")
        ax.set_xlabel("vehicle speed (m/s)")
        ax.set_ylabel(f"{label} pedestrian velocity (m/s)")
        ax.legend(fontsize=8)
    fig.suptitle(f"Prediction and conformal region against vehicle speed (vehicle {gap:g} m before the pedestrian)")
    return save_figure(fig, path)


def plot_collision_vs_alpha(metrics, path):
    """Measured collision rate and episode miscoverage against alpha, with intervals and guarantee lines."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    grid = np.linspace(0, 0.55, 12)
    for score, c in (("paper", "tab:blue"), ("joint", "tab:orange")):
        rows = sorted((m for m in metrics if m.name == "sparc" and m.score == score), key=lambda m: m.alpha)
        if not rows:
            continue
        a = np.array([m.alpha for m in rows])
        for ax, value, ci in ((axes[0], [m.collision_rate for m in rows], [m.collision_ci95 for m in rows]),
                              (axes[1], [1 - m.coverage_episode for m in rows],
                               [(1 - m.coverage_episode_ci95[1], 1 - m.coverage_episode_ci95[0]) for m in rows])):
            value, ci = np.array(value), np.array(ci)
            ax.errorbar(a, value, yerr=[value - ci[:, 0], ci[:, 1] - value], marker="o", color=c, capsize=3,
                        label=f"{score} score")
        rel = [m.relative_collision_rate for m in rows]
        if all(r is not None for r in rel):
            axes[0].plot(a, rel, ls=":", marker="s", color=c, label=f"{score} score, relative to reference")
    axes[0].plot(grid, grid, "k--", label="y = alpha (paper's claim)")
    axes[1].plot(grid, grid, "k--", label="joint guarantee: alpha")
    axes[1].plot(grid, np.minimum(2 * grid, 1), "k:", label="paper score guarantee: 2 alpha (union bound)")
    axes[0].set_ylabel("collision rate")
    axes[1].set_ylabel("episode miscoverage (closed loop)")
    for ax in axes:
        ax.set_xlabel("alpha")
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_training(training: dict, path):
    """Training and validation loss per epoch (``training``: :meth:`TrainResult.to_dict`)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2))
    train, val = training["train_loss"], training["val_loss"]
    ax.plot(np.arange(1, len(train) + 1), train, label="train")
    if val:
        ax.plot(np.arange(1, len(val) + 1), val, label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (standardised)")
    ax.legend()
    return save_figure(fig, path)


def animate_episodes(scenario, runs: dict, episodes, path, *, stride: int = 2, fps: int = 10):
    """GIF of ``episodes`` (recorded indices) side by side for each run in ``runs``: road, vehicle,
    pedestrian, the region the controller used, and the vehicle's speed. The still parts are drawn
    once; each frame redraws the moving ones over them (blitting) and keeps the canvas's pixels."""
    plt = pyplot()

    from matplotlib.patches import Circle, Rectangle
    from PIL import Image

    names = list(runs)
    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4.2), squeeze=False)
    artists = []
    x0, x1 = scenario.crosswalk_centre - 20, scenario.crosswalk_centre + 8
    for ax, name in zip(axes[0], names):
        _draw_road(ax, scenario)
        ax.set_xlim(x0, x1)
        ax.set_ylim(scenario.lane_y - 9, scenario.lane_y + 5)
        veh = Circle((0, 0), scenario.d_safe, color="tab:blue", alpha=0.5, animated=True)
        ped = ax.plot([], [], "o", color="tab:red", animated=True)[0]
        box = Rectangle((0, 0), 0, 0, fill=False, color="tab:orange", lw=1.5, animated=True)
        ax.add_patch(veh)
        ax.add_patch(box)
        text = ax.text(x0 + 0.5, scenario.lane_y + 4, "", fontsize=8, va="top", animated=True)
        artists.append((veh, ped, box, text))
    steps = scenario.steps
    fig.canvas.draw()  # the still parts (animated artists are left out)
    still = fig.canvas.copy_from_bbox(fig.bbox)
    frames = []
    for e, t in ((e, t) for e in episodes for t in range(0, steps + 1, stride)):
        fig.canvas.restore_region(still)
        for (veh, ped, box, text), name in zip(artists, names):
            sim = runs[name]
            tr = sim.trajectories
            p = tr.vehicle_position[e, t]
            y = tr.agent_position[e, t, 0]
            veh.center = (p[0], p[1])
            ped.set_data([y[0]], [y[1]])
            tt = min(t, steps - 1)
            lo, hi = tr.region_lower[e, tt, 0], tr.region_upper[e, tt, 0]
            if np.all(np.isfinite(lo)):
                box.set_xy((lo[0], lo[1]))
                box.set_width(hi[0] - lo[0])
                box.set_height(hi[1] - lo[1])
            speed = np.hypot(*tr.vehicle_velocity[e, t])
            hit = sim.summary.collision_step[e]
            slower = speed < np.hypot(*tr.vehicle_velocity[e, 0]) - 1e-6
            state = "COLLISION" if 0 <= hit <= t else ("braking" if slower else "")
            text.set_text(f"{name}  episode {e}  t={t * scenario.dt:.1f}s  v={speed:.1f} m/s  {state}")
            for artist in sorted((veh, ped, box, text), key=lambda a: a.get_zorder()):  # as a full draw does
                artist.axes.draw_artist(artist)
        rgba = Image.frombuffer("RGBA", fig.canvas.get_width_height(), bytes(fig.canvas.buffer_rgba()))
        frames.append(rgba.convert("RGB"))  # opaque: RGB frames quantise to a GIF's palette better
    plt.close(fig)
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return atomic_write_bytes(path, buf.getvalue())


def plot_shadow_clip(result, data, path, clip: str | None = None) -> Path:
    """A shadow replay's clip (default the busiest: most agent-steps): the pedestrians' tracks, the ego's route and
    every agent's boxes at a few steps (left); the recorded, filtered and largest safe speeds
    (right). ``result``: a :class:`sparc.shadow.ShadowResult` of ``data``'s clips."""
    a, s = result.agent_steps, result.steps
    if clip is None:
        clip = result.clips[int(np.argmax(np.bincount(a["agent_clip"], minlength=len(result.clips))))]
    index = result.clips.index(clip)
    c = next(c for c in data.clips if c.name == clip)
    plt = pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [1.1, 1]})
    for tr in c.tracks:
        left.plot(tr.position[:, 0], tr.position[:, 1], color="0.6", lw=0.8)
    ego_rows = [e for e, ego in enumerate(result.egos) if ego.clip == clip]
    for e in ego_rows:
        ego = result.egos[e]
        pts = ego.route.points
        left.plot(pts[:, 0], pts[:, 1], color="tab:red", lw=2, label="ego route" if e == ego_rows[0] else None)
    mine = np.flatnonzero(a["agent_clip"] == index)
    if len(mine):
        steps = np.unique(a["agent_step"][mine])
        for t in steps[np.linspace(0, len(steps) - 1, min(4, len(steps))).astype(int)]:
            for i in mine[a["agent_step"][mine] == t]:
                tr = c.tracks[a["agent_track"][i]]
                row = t - int(tr.k[0])
                for box in range(0, result.horizon, max(1, result.horizon // 4)):
                    lo = a["centre"][i, box] - a["half"][i, box]
                    w, h = 2 * a["half"][i, box]
                    left.add_patch(plt.Rectangle(lo, w, h, fill=False, color="tab:blue", lw=0.6, alpha=0.7))
                left.plot(*tr.position[row], "k.", ms=4)
    left.set_aspect("equal")
    left.set_title(f"{clip}: boxes at 4 steps, every {max(1, result.horizon // 4)}th horizon", fontsize=10)
    left.legend(loc="best", fontsize=8)
    rows = np.flatnonzero(s["step_clip"] == index)
    t = np.arange(len(rows)) * data.dt
    right.plot(t, s["recorded"][rows], label="recorded speed", color="k")
    right.plot(t, s["largest"][rows], label="largest safe speed", color="tab:green")
    right.plot(t, s["filtered"][rows], label="SPARC's speed (filtered recorded)", color="tab:blue", ls="--")
    bad = rows[s["intervention"][rows]]
    right.plot((bad - rows[0]) * data.dt, s["recorded"][bad], "rx", ms=4, label="intervention")
    right.set_xlabel("time (s)")
    right.set_ylabel("speed (m/s)")
    right.set_title(f"alpha = {result.config.alpha:g}, d_safe = {result.config.d_safe:g} m")
    right.legend(fontsize=8)
    return save_figure(fig, path)


def write_study_figures(study, config, predictor, calibrators) -> None:
    """All figures of the crosswalk study into ``study.out``."""
    out, scenario = study.out, config.scenario
    by_key = {(s.controller["name"], s.controller["score"], s.controller["alpha"]): s for s in study.simulations}
    reference = by_key[("reference", None, None)]
    vanilla = by_key[("vanilla_cbf", None, None)]
    a0 = config.alphas[0]
    sparc = by_key[("sparc", "paper", a0)]
    plot_scenario_map(scenario, {"Random (reference only)": reference, f"SPARC alpha={a0:g}": sparc},
                      out / "fig3_map.png")
    plot_score_histograms(calibrators["paper"], config.alphas, out / "fig4_scores.png")
    plot_prediction_vs_speed(predictor, scenario, {k: calibrators[k] for k in ("paper", "joint")}, a0,
                             out / "fig5_prediction.png")
    plot_collision_vs_alpha(study.metrics, out / "collision_vs_alpha.png")
    recorded = len(reference.trajectories) if reference.trajectories is not None else 0
    if recorded:
        collided = np.flatnonzero(reference.summary.collided[:recorded])
        picks = list(collided[:2]) or [0]
        animate_episodes(scenario, {f"SPARC alpha={a0:g}": sparc, "Vanilla CBF": vanilla}, picks,
                         out / "episodes.gif")
