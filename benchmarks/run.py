"""SPARC benchmarks: one entry point, one JSON object per figure.

    python benchmarks/run.py [--quick] [--out FILE] [--only GROUP,...]

Prints one JSON object per line per figure, ``{"name", "value", "unit", "compared_to", "ratio",
"target", "met", ...context}``, and writes them all (with the machine's description) to
``--out`` (default ``benchmarks/results/latest.json``), atomically, after every group. Groups:

* ``throughput``: closed-loop episode-steps/s of SPARC with the paper's MLP on a local pool,
  beside the MLP's forward pass alone on the same pool; the serial rate.
* ``qp``: the batched exact CBF-QP against daqp called once per episode-step: speed and the
  largest difference in the controls.
* ``training``: paper-scale training (1e6 samples, 50 epochs) at batch 4096 and 1024 with one
  PyTorch thread, and the rate with two threads.
* ``end_to_end``: wall time and peak memory of ``sparc reproduce --full`` as a subprocess.
* ``scaling``: closed-loop time for 1e3..1e6 episodes, its log-log exponent, peak memory.
* ``social_force``: one step of the paper's and the released social-force pedestrians per
  pedestrian-step at N = 1, 3, 9 (5000 episodes), the paper's against its numpy code before the
  compiled kernels (before / after ratio, and the largest difference of a velocity relative to its
  norm: that code takes norms with ``hypot``, the kernels with ``sqrt(x^2 + y^2)``).
* ``path_filter``: the path filter per episode-step on 15-step regions at N = 1, 3, 9 (5000
  episodes), against its numpy code (before / after ratio, identical controls, the clearance within
  ``h_max_ulp`` ulp).
* ``latency``: one robot (batch 1): median and 95th percentile of one ``sparc.runtime.Runtime.act``
  with the one-step CBF and the path filter at N = 1, 3, 9, beside the SPARC authors' released
  controller on the same states where ``--authors-repo`` gives a checkout of their code.
* ``crowd_latency``: one robot among agents that come and go (``Runtime.act`` with ids, the
  per-agent coupled forecaster): median and p95 at 1, 10, 30 and 100 agents present, both filters,
  and the target ``t(100) <= 12 t(10)``.

``--quick`` runs every group at tiny sizes (well under a minute); its figures say nothing
about speed, only that the benchmarks work. Timings on a shared machine are noisy: speeds are
medians over repeats and compared as ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import pickle
import platform
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # the helper modules, also for spawned workers (they inherit sys.path)
    sys.path.insert(0, str(HERE))

log = logging.getLogger("benchmarks")

#: Figure names of every group, in the order they are printed.
GROUPS = {
    "throughput": ("closed_loop_throughput", "mlp_forward_throughput", "mlp_forward_peak_share",
                   "closed_loop_throughput_serial"),
    "qp": ("qp_closed_loop_speedup", "qp_filter_speedup", "qp_filter_speedup_replayed", "qp_control_max_abs_diff"),
    "training": ("training_wall_time", "training_wall_time_batch1024", "training_wall_time_2threads"),
    "end_to_end": ("reproduce_full_wall_time", "reproduce_full_peak_memory"),
    "scaling": ("scaling_exponent", "scaling_exponent_large", "scaling_peak_memory"),
    "social_force": tuple(f"social_force_step_{m}_n{n}" for m in ("paper", "released") for n in (1, 3, 9)),
    "path_filter": tuple(f"path_filter_step_n{n}" for n in (1, 3, 9)),
    "latency": tuple(f"latency_{k}_N{n}" for n in (1, 3, 9) for k in ("cbf", "path")),
    "crowd_latency": tuple(f"crowd_latency_{k}_{n}" for k in ("cbf", "path")
                           for n in ("N1", "N10", "N30", "N100", "ratio_100_10")),
    "authors_full": ("authors_full_wall_time",),
}
#: Groups that run only when named in ``--only`` (``authors_full`` takes about an hour).
OPT_IN = ("authors_full",)
GB = 1e9


@dataclass(frozen=True, kw_only=True)
class BenchConfig:
    """Sizes and threads of every benchmark. ``full()`` is what the figures are about;
    ``quick_sizes()`` only checks that everything runs."""

    quick: bool = False
    workers: int = 2
    threads_per_worker: int = 1
    train_threads: int = 1
    threads_compare: int = 2
    compare_epochs: int = 5
    repeats: int = 5
    # predictor used in the closed loop (speed does not depend on how well it is trained)
    setup_trajectories: int = 500
    setup_cal_trajectories: int = 200
    setup_epochs: int = 3
    alpha: float = 0.15
    # throughput
    episodes: int = 100_000
    shard_size: int | None = None  # None: sparc.simulation.DEFAULT_SHARD_SIZE
    serial_episodes: int = 100_000
    matmul_size: int = 1024
    matmul_repeats: int = 30
    # qp
    qp_episodes: int = 2_000
    # training
    train_trajectories: int = 10_000
    val_trajectories: int = 1_000
    epochs: int = 50
    batch_sizes: tuple[int, int] = (4096, 1024)
    # end to end
    reproduce_args: tuple[str, ...] = ("--full",)
    authors_args: tuple[str, ...] = ("--full",)
    # scaling
    scaling_episodes: tuple[int, ...] = (1_000, 10_000, 100_000, 1_000_000)
    scaling_shard_size: int | None = None
    # compiled kernels (social force, path filter): episodes per batch and the pedestrian counts
    kernel_episodes: int = 5_000
    kernel_counts: tuple[int, ...] = (1, 3, 9)
    kernel_repeats: int = 7
    # batch-1 latency of the runtime (and of the authors' controller, where their checkout is given)
    latency_steps: int = 3_000
    latency_authors_calls: int = 500
    crowd_latency_steps: int = 1_000
    authors_repo: str | None = None

    @classmethod
    def full(cls) -> "BenchConfig":
        return cls()

    @classmethod
    def quick_sizes(cls) -> "BenchConfig":
        return cls(quick=True, repeats=1, setup_trajectories=60, setup_cal_trajectories=40, setup_epochs=1,
                   episodes=4_000, shard_size=1_000, serial_episodes=2_000, matmul_size=128, qp_episodes=100,
                   train_trajectories=100, val_trajectories=20, epochs=2,
                   reproduce_args=("--episodes", "200", "--train-trajectories", "50", "--epochs", "1",
                                   "--no-figures"),
                   authors_args=("--pedestrians", "1", "--episodes", "200", "--train-trajectories", "50",
                                 "--epochs", "1", "--open-loop-episodes", "0", "--closed-loop-trajectories", "20"),
                   scaling_episodes=(500, 1_000, 2_000, 4_000), scaling_shard_size=500,
                   kernel_episodes=200, kernel_repeats=1, latency_steps=100, latency_authors_calls=10,
                   crowd_latency_steps=30)

    @property
    def shard(self) -> int:
        from sparc.simulation import DEFAULT_SHARD_SIZE

        return self.shard_size or DEFAULT_SHARD_SIZE


def figure(name: str, value, unit: str, *, compared_to=None, ratio=None, target=None, met=None, **context) -> dict:
    """One benchmark figure; ``target`` says in words what ``met`` checks."""
    return {"name": name, "value": _num(value), "unit": unit, "compared_to": compared_to, "ratio": _num(ratio),
            "target": target, "met": met, **context}


def _num(v):
    return None if v is None else float(v)


def _median(values) -> float:
    return float(np.median(np.asarray(values, dtype=float)))


def _fit_exponent(episodes, seconds) -> float:
    """Least-squares slope of ``log t`` against ``log N``."""
    return float(np.polyfit(np.log(np.asarray(episodes, float)), np.log(np.asarray(seconds, float)), 1)[0])


def machine() -> dict:
    import torch

    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count()
    return {"cpus": cpus, "cpu": _cpu_model(), "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__, "numpy_simd": _numpy_simd(), "torch": torch.__version__,
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(), "load_average": list(os.getloadavg())}


def _cpu_model() -> str | None:
    """The processor's name (``/proc/cpuinfo``; None elsewhere): BLAS and numpy pick their kernels,
    and so the last bits of fits and sums, by the processor."""
    try:
        with open("/proc/cpuinfo") as info:
            return next((line.split(":", 1)[1].strip() for line in info if line.startswith("model name")), None)
    except OSError:
        return None


def _numpy_simd() -> list[str]:
    """The vector extensions numpy's kernels use on this processor (einsum's sum order depends on their width)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # pragma: no cover - a numpy without the table
        return []
    return sorted(name for name in ("AVX2", "FMA3", "AVX512F", "AVX512_SKX", "ASIMD") if __cpu_features__.get(name))


# ---------------------------------------------------------------------------------------------
# the closed-loop controller shared by the throughput, qp and scaling groups


@dataclass
class Setup:
    scenario: object
    predictor: object
    radius: np.ndarray
    alpha: float
    train_seconds: float

    def controller(self, safety_filter=None, backend: str = "auto"):
        """SPARC with the calibrated radius, around ``safety_filter`` (or a new one of ``backend``)."""
        from sparc.control import SPARCController
        from sparc.safety import SafetyFilter

        sc = self.scenario
        if safety_filter is None:
            safety_filter = SafetyFilter(system=sc.system, d_safe=sc.d_safe, gamma=1.0, backend=backend)
        return SPARCController(self.predictor, self.radius, safety_filter, sc.dt, score="paper", alpha=self.alpha)


def make_setup(cfg: BenchConfig) -> Setup:
    """The paper's MLP (history 5, hidden 64-64), trained briefly on ``sparc.data.collect`` data,
    and the paper score's conformal radius at ``cfg.alpha``."""
    from sparc.mlp import TrainConfig
    from sparc.models.scenarios import CrosswalkScenario
    from sparc.pipeline import FitConfig, fit

    scenario = CrosswalkScenario()
    fitted = fit(scenario, FitConfig(train_trajectories=cfg.setup_trajectories,
                                     val_trajectories=max(cfg.setup_trajectories // 10, 1),
                                     cal_trajectories=cfg.setup_cal_trajectories,
                                     train=TrainConfig(epochs=cfg.setup_epochs, hidden=(64, 64)), seed=1))
    return Setup(scenario, fitted.predictor, fitted.calibrators["paper"].radius(cfg.alpha), cfg.alpha,
                 fitted.timings["train"])


def make_pool(cfg: BenchConfig, setup: Setup):
    """``sparc.execution.local_executor(workers)``, warmed: every worker started, imports done."""
    from _pool import warm
    from sparc.execution import local_executor

    pool = local_executor(cfg.workers, threads_per_worker=cfg.threads_per_worker)
    if pool is not None:
        pids = {f.result() for f in [pool.submit(warm, setup.predictor, 0.5) for _ in range(cfg.workers)]}
        log.info("pool of %d workers warm (pids %s)", cfg.workers, sorted(pids))
    return pool


# ---------------------------------------------------------------------------------------------
# 1. throughput


def _forward_on_pool(pool, predictor, episodes: int, shard: int, steps: int) -> float:
    """Wall seconds of ``steps`` forward passes per shard for every shard of ``episodes``, on ``pool``."""
    from _pool import forward_shard

    sizes = [min(shard, episodes - i) for i in range(0, episodes, shard)]
    start = time.perf_counter()
    if pool is None:
        for i, size in enumerate(sizes):
            forward_shard(predictor, size, steps, i)
    else:
        for f in [pool.submit(forward_shard, predictor, size, steps, i) for i, size in enumerate(sizes)]:
            f.result()
    return time.perf_counter() - start


def _matmul_peak(pool, cfg: BenchConfig) -> float:
    """float32 matrix-multiply FLOP/s of the pool's workers at once (summed), or of this process."""
    from _pool import matmul_rate

    if pool is None:
        return matmul_rate(cfg.matmul_size, cfg.matmul_repeats)
    futures = [pool.submit(matmul_rate, cfg.matmul_size, cfg.matmul_repeats) for _ in range(cfg.workers)]
    return sum(f.result() for f in futures)


def _forward_flops(predictor) -> int:
    """Floating-point operations of one forward pass: 2 per multiply-add of each layer."""
    widths = [predictor.history * predictor.features, *predictor.hidden, 2 * predictor.agents]
    return 2 * sum(a * b for a, b in zip(widths, widths[1:]))


def bench_throughput(cfg: BenchConfig, setup: Setup, pool) -> list[dict]:
    import torch

    from sparc.simulation import simulate

    sc, ctl, shard = setup.scenario, setup.controller(), cfg.shard
    steps = sc.steps
    simulate(sc, ctl, episodes=cfg.workers * min(shard, 200), shard_size=min(shard, 200), executor=pool)  # warm-up
    loop, forward = [], []
    for _ in range(cfg.repeats):
        res = simulate(sc, ctl, episodes=cfg.episodes, seed=0, shard_size=shard, executor=pool)
        loop.append(cfg.episodes * steps / res.seconds)
        forward.append(cfg.episodes * steps / _forward_on_pool(pool, setup.predictor, cfg.episodes, shard, steps))
    ratios = [a / b for a, b in zip(loop, forward)]
    peak = _matmul_peak(pool, cfg)
    flops = _forward_flops(setup.predictor)
    share = _median(forward) * flops / peak
    torch.set_num_threads(1)
    serial = []
    for _ in range(cfg.repeats):
        res = simulate(sc, ctl, episodes=cfg.serial_episodes, seed=0, shard_size=shard)
        serial.append(cfg.serial_episodes * steps / res.seconds)
    pool_ctx = dict(workers=cfg.workers, threads_per_worker=cfg.threads_per_worker, shard_size=shard, steps=steps,
                    repeats=cfg.repeats)
    value, ratio = _median(loop), _median(ratios)
    return [
        figure("closed_loop_throughput", value, "episode-steps/s", compared_to="mlp_forward_throughput",
               ratio=ratio, target="ratio (loop / forward alone, median over repeats) >= 0.6",
               met=bool(ratio >= 0.6),
               best=max(loop), best_ratio=max(ratios), episodes=cfg.episodes, **pool_ctx, runs=loop, ratios=ratios,
               controller=ctl.describe(),
               predictor={"history": 5, "hidden": [64, 64], "features": setup.predictor.features},
               radius_m_per_s=setup.radius.tolist(), scenario="CrosswalkScenario()"),
        figure("mlp_forward_throughput", _median(forward), "episode-steps/s", best=max(forward),
               note="predictor.predict on float32 windows (shard, 5, 6), `steps` passes per shard, same pool",
               episodes=cfg.episodes, **pool_ctx, runs=forward),
        figure("mlp_forward_peak_share", share, "of float32 matmul peak", target="value >= 0.4", met=bool(share >= 0.4),
               flops_per_forward=flops, forward_flops_per_s=_median(forward) * flops, matmul_peak_flops_per_s=peak,
               method=f"peak: products of two ({cfg.matmul_size}, {cfg.matmul_size}) float32 matrices, one per "
                      "worker at once, summed; forward: 2 x multiply-adds of the three layers per episode-step",
               **pool_ctx),
        figure("closed_loop_throughput_serial", _median(serial), "episode-steps/s", best=max(serial),
               compared_to="closed_loop_throughput", ratio=value / _median(serial),
               note="ratio: speed-up of the pool over one process", episodes=cfg.serial_episodes, workers=1,
               threads=torch.get_num_threads(), shard_size=shard, steps=steps, repeats=cfg.repeats, runs=serial),
    ]


# ---------------------------------------------------------------------------------------------
# 2. the batched exact QP against daqp once per episode-step


class _TimedFilter:
    """A safety filter that adds up the wall time of its calls and, if ``keep``, keeps their inputs
    and outputs (so the same observations can go through another filter)."""

    def __init__(self, inner, keep: bool = False):
        self.inner, self.keep = inner, keep
        self.seconds, self.calls = 0.0, []

    def __call__(self, x, u_ref, region, lead_time=None):
        start = time.perf_counter()
        result = self.inner(x, u_ref, region, lead_time=lead_time)
        self.seconds += time.perf_counter() - start
        if self.keep:
            self.calls.append((x.copy(), u_ref.copy(), region.centre.copy(), np.array(region.half_width),
                               result.u.copy(), result.feasible.copy()))
        return result


def bench_qp(cfg: BenchConfig, setup: Setup) -> list[dict]:
    import torch

    from sparc.regions import BoxRegion
    from sparc.safety import SafetyFilter
    from sparc.simulation import simulate

    torch.set_num_threads(1)
    sc, n = setup.scenario, cfg.qp_episodes
    filters = {b: SafetyFilter(system=sc.system, d_safe=sc.d_safe, gamma=1.0, backend=b) for b in ("auto", "daqp")}
    loop_s = {b: [] for b in filters}
    filter_s = {b: [] for b in filters}
    controls, summaries = {}, {}
    for filt in filters.values():  # warm-up: the first call loads the compiled kernels from numba's cache
        simulate(sc, setup.controller(filt), episodes=min(n, 100), seed=7, shard_size=max(n, cfg.shard))
    for _ in range(cfg.repeats):
        for b, filt in filters.items():
            timed = _TimedFilter(filt)
            res = simulate(sc, setup.controller(timed), episodes=n, seed=7, shard_size=max(n, cfg.shard),
                           record=n)
            loop_s[b].append(res.seconds)
            filter_s[b].append(timed.seconds)
            controls[b], summaries[b] = res.trajectories.control, res.summary
    closed_loop_diff = float(np.max(np.abs(controls["auto"] - controls["daqp"])))
    # the same observations through both filters: the exact path's own filter inputs
    kept = _TimedFilter(filters["auto"], keep=True)
    simulate(sc, setup.controller(kept), episodes=n, seed=7, shard_size=max(n, cfg.shard))
    same_obs_diff, feasible_disagree = 0.0, 0
    calls = [(x, u_ref, BoxRegion(centre, half)) for x, u_ref, centre, half, _, _ in kept.calls]
    for (x, u_ref, region), (*_, u, feasible) in zip(calls, kept.calls):
        other = filters["daqp"](x, u_ref, region)
        same_obs_diff = max(same_obs_diff, float(np.max(np.abs(other.u - u))))
        feasible_disagree += int(np.sum(other.feasible != feasible))
    # the recorded calls again, one after the other outside the loop (caches warm between calls)
    replay_s = {b: [] for b in filters}
    for _ in range(cfg.repeats):
        for b, filt in filters.items():
            start = time.perf_counter()
            for x, u_ref, region in calls:
                filt(x, u_ref, region)
            replay_s[b].append(time.perf_counter() - start)
    replay_ratios = [d / e for d, e in zip(replay_s["daqp"], replay_s["auto"])]
    if closed_loop_diff <= 1e-8:
        method, diff = "closed-loop trajectories (record=all episodes), step by step", closed_loop_diff
    else:
        method = "filter outputs on identical observations (the exact path's recorded filter inputs)"
        diff = same_obs_diff
    steps = n * sc.steps
    exact_t, daqp_t = _median(loop_s["auto"]), _median(loop_s["daqp"])
    exact_f, daqp_f = _median(filter_s["auto"]), _median(filter_s["daqp"])
    # each repeat runs both backends back to back: the median of the paired ratios is robust to load drifts
    loop_ratios = [d / e for d, e in zip(loop_s["daqp"], loop_s["auto"])]
    filter_ratios = [d / e for d, e in zip(filter_s["daqp"], filter_s["auto"])]
    ctx = dict(episodes=n, steps=sc.steps, workers=1, threads=torch.get_num_threads(), repeats=cfg.repeats,
               seed=7, backend='SafetyFilter default "auto" (exact batched, one agent) vs backend="daqp"')
    return [
        figure("qp_closed_loop_speedup", steps / exact_t, "episode-steps/s", compared_to="daqp per episode-step",
               ratio=_median(loop_ratios), ratios=loop_ratios, daqp_steps_per_s=steps / daqp_t,
               exact_seconds=loop_s["auto"], daqp_seconds=loop_s["daqp"], **ctx),
        figure("qp_filter_speedup", steps / exact_f, "episode-steps/s",
               compared_to="daqp per episode-step (filter calls only)", ratio=_median(filter_ratios),
               target="ratio (median over repeats) >= 60 (a regression guard)", met=bool(_median(filter_ratios) >= 60),
               ratios=filter_ratios, daqp_steps_per_s=steps / daqp_f,
               note="time inside SafetyFilter.__call__ in the same closed-loop runs", **ctx),
        figure("qp_filter_speedup_replayed", steps / _median(replay_s["auto"]), "episode-steps/s",
               compared_to="daqp per episode-step (the recorded filter calls replayed)",
               ratio=_median(replay_ratios), ratios=replay_ratios,
               daqp_steps_per_s=steps / _median(replay_s["daqp"]),
               note="the closed loop's filter inputs called again one after the other, outside the loop: the "
                    "filter's own cost without the loop's cache traffic between calls", **ctx),
        figure("qp_control_max_abs_diff", diff, "m/s", target="value <= 1e-8", met=bool(diff <= 1e-8),
               method=method, closed_loop_max_abs_diff=closed_loop_diff,
               same_observations_max_abs_diff=same_obs_diff, feasibility_disagreements=feasible_disagree,
               active_steps={b: int(s.active_steps.sum()) for b, s in summaries.items()},
               infeasible_steps={b: int(s.infeasible_steps.sum()) for b, s in summaries.items()},
               **ctx),
    ]


# ---------------------------------------------------------------------------------------------
# 3. training


def bench_training(cfg: BenchConfig) -> list[dict]:
    """Paper-scale training at batch 4096 and 1024 with ``train_threads`` PyTorch threads, and the
    rate with ``threads_compare`` threads measured over ``compare_epochs`` epochs (the per-epoch
    cost is constant, so the 50-epoch time is extrapolated; a full run with 2 threads on a
    loaded machine can take many times longer). Each figure's ``matmul_floor_s`` is the time its
    matrix products alone would take at the float32 matmul peak of the same threads, measured
    beside it, and ``matmul_share`` that floor over the training time."""
    import torch

    from _pool import matmul_rate
    from sparc.mlp import TrainConfig, train_mlp
    from sparc.models.scenarios import CrosswalkScenario
    from sparc.pipeline import FitConfig, collect_splits, training_samples

    sizes = FitConfig(train_trajectories=cfg.train_trajectories, val_trajectories=cfg.val_trajectories,
                      cal_trajectories=1, seed=11)
    parts = collect_splits(CrosswalkScenario(), sizes)
    (x, y), (xv, yv) = training_samples(parts["train"], 5), training_samples(parts["val"], 5)
    del parts
    plan = (("training_wall_time", cfg.batch_sizes[0], cfg.train_threads, cfg.epochs),
            (f"training_wall_time_batch{cfg.batch_sizes[1]}", cfg.batch_sizes[1], cfg.train_threads, cfg.epochs),
            (f"training_wall_time_{cfg.threads_compare}threads", cfg.batch_sizes[0], cfg.threads_compare,
             min(cfg.compare_epochs, cfg.epochs)))
    out, base = [], None
    try:
        for name, batch, threads, epochs in plan:
            torch.set_num_threads(threads)
            config = TrainConfig(epochs=epochs, batch_size=batch, hidden=(64, 64))
            start = time.perf_counter()
            model, result = train_mlp(x, y, config, seed=0, val_inputs=xv, val_targets=yv)
            wall = time.perf_counter() - start
            per_s = result.samples * epochs / result.seconds
            seconds = result.samples * cfg.epochs / per_s  # = result.seconds unless extrapolated
            # a sample's products (forward; backward to the weights, and to the inputs of all but the
            # first layer) at this many threads' matmul peak
            first_layer = 2 * model.history * model.features * model.hidden[0]
            peak = matmul_rate(cfg.matmul_size, cfg.matmul_repeats)
            gemm_s = (3 * _forward_flops(model) - first_layer) * result.samples * cfg.epochs / peak
            ctx = dict(samples=result.samples, epochs=cfg.epochs, epochs_measured=epochs, batch_size=batch,
                       threads=torch.get_num_threads(), samples_per_s=per_s, wall_with_standardisation_s=wall,
                       final_train_loss=result.train_loss[-1], val_samples=len(xv), matmul_peak_flops=peak,
                       matmul_floor_s=gemm_s, matmul_share=gemm_s / seconds)
            if epochs == cfg.epochs:
                ctx["final_val_loss"] = result.val_loss[-1]
            if base is None:
                base = (seconds, result.val_loss[-1])
                out.append(figure(name, seconds, "s", target="value <= 90 s", met=bool(seconds <= 90), **ctx))
            else:
                if epochs == cfg.epochs:
                    ctx["val_loss_relative_change"] = (result.val_loss[-1] - base[1]) / base[1]
                else:
                    ctx["note"] = f"wall time extrapolated from {epochs} epochs"
                out.append(figure(name, seconds, "s", compared_to="training_wall_time", ratio=seconds / base[0],
                                  **ctx))
    finally:
        torch.set_num_threads(1)
    return out


# ---------------------------------------------------------------------------------------------
# 4. end to end


def _run_subprocess(cmd: list[str], *, sample: bool = False):
    """Run ``cmd`` in its own process group; on any exception here (e.g. SIGTERM) stop that whole
    group, so no worker of it is left behind. Returns ``(status, stdout, stderr, sampler)``, where
    ``sampler`` (if ``sample``) holds the sampled peak memory of the process tree."""
    from _procmem import TreeSampler

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    sampler = TreeSampler(proc.pid, interval=0.2) if sample else None
    if sampler is not None:
        sampler.start()
    try:
        stdout, stderr = proc.communicate()
    except BaseException:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait()
        raise
    finally:
        if sampler is not None:
            sampler.stop()
    return proc.returncode, stdout, stderr, sampler


def bench_end_to_end(cfg: BenchConfig) -> list[dict]:
    with tempfile.TemporaryDirectory(prefix="sparc-bench-") as tmp:
        report = Path(tmp) / "rusage.json"
        out = Path(tmp) / "results"
        cmd = [sys.executable, "-m", "sparc.cli", "reproduce", *cfg.reproduce_args, "--out", str(out), "--quiet"]
        wrapper = [sys.executable, str(HERE / "_procmem.py"), "--report", str(report), "--"]
        start = time.perf_counter()
        code, _, stderr, sampler = _run_subprocess(wrapper + cmd, sample=True)
        wall = time.perf_counter() - start
        if code != 0:
            raise RuntimeError(f"sparc reproduce exited with status {code}: {stderr.strip()[-2000:]}")
        usage = json.loads(report.read_text())
        timings = json.loads((out / "results.json").read_text()).get("timings_s", {})
    peak = max(sampler.peak_rss, usage["max_single_process_rss_bytes"])
    shown = "sparc reproduce " + " ".join(cfg.reproduce_args) + " --out <tmpdir> --quiet"
    workers = (cfg.reproduce_args[cfg.reproduce_args.index("--workers") + 1] if "--workers" in cfg.reproduce_args
               else "default (all CPUs)")
    ctx = dict(command=shown, workers=workers, quick=cfg.quick)
    return [
        figure("reproduce_full_wall_time", usage["seconds"], "s", target="value <= 90 s",
               met=bool(usage["seconds"] <= 90), stage_timings_s=timings, wall_with_wrapper_s=wall,
               children_cpu_s=usage["children_user_s"] + usage["children_system_s"], **ctx),
        figure("reproduce_full_peak_memory", peak / GB, "GB", target="value <= 3 GB", met=bool(peak <= 3 * GB),
               method="max(sampled peak of summed VmRSS over the process tree every 0.2 s, "
                      "getrusage(RUSAGE_CHILDREN).ru_maxrss of the largest single process)",
               sampled_tree_rss_gb=sampler.peak_rss / GB, sampled_tree_pss_gb=sampler.peak_pss / GB,
               max_single_process_rss_gb=usage["max_single_process_rss_bytes"] / GB,
               processes=sampler.peak_processes, **ctx),
    ]


def bench_authors_full(cfg: BenchConfig) -> list[dict]:
    """``sparc benchmark authors`` at ``cfg.authors_args`` (default ``--full``: every column at 1e5
    episodes, N = 1, 3, 5, 7, 9, fitting included) for both pedestrian models, one after the other."""
    runs = {}
    with tempfile.TemporaryDirectory(prefix="sparc-bench-") as tmp:
        for model in ("paper", "released"):
            out = Path(tmp) / model
            cmd = [sys.executable, "-m", "sparc.cli", "benchmark", "authors", *cfg.authors_args,
                   "--pedestrian-model", model, "--no-figures", "--quiet", "--out", str(out)]
            start = time.perf_counter()
            code, _, stderr, _ = _run_subprocess(cmd)
            if code != 0:
                raise RuntimeError(f"sparc benchmark authors exited with status {code}: {stderr.strip()[-2000:]}")
            found = sorted(out.glob("authors*.json"))
            if not found:
                raise RuntimeError(f"sparc benchmark authors wrote no authors*.json in {out}")
            doc = json.loads(found[0].read_text())
            runs[model] = {"wall_s": time.perf_counter() - start,
                           "stage_timings_s": {n: st["timings_s"] for n, st in doc["studies"].items()}}
    total = sum(r["wall_s"] for r in runs.values())
    return [figure("authors_full_wall_time", total, "s", target="value <= 1800 s (both pedestrian models)",
                   met=bool(total <= 1800), command="sparc benchmark authors " + " ".join(cfg.authors_args)
                   + " --pedestrian-model paper|released --no-figures --quiet", runs=runs, quick=cfg.quick)]


# ---------------------------------------------------------------------------------------------
# 5. scaling


def bench_scaling(cfg: BenchConfig, setup: Setup) -> list[dict]:
    from sparc.metrics import EpisodeSummary
    from sparc.simulation import DEFAULT_SHARD_SIZE, simulate

    shard = cfg.scaling_shard_size or DEFAULT_SHARD_SIZE
    with tempfile.TemporaryDirectory(prefix="sparc-bench-") as tmp:
        path = Path(tmp) / "controller.pkl"
        path.write_bytes(pickle.dumps(setup.controller()))
        cmd = [sys.executable, str(HERE / "_scaling.py"), "--controller", str(path), "--shard-size", str(shard),
               "--workers", str(cfg.workers), "--episodes", *map(str, cfg.scaling_episodes)]
        code, stdout, stderr, _ = _run_subprocess(cmd)
    if code != 0:
        raise RuntimeError(f"_scaling.py exited with status {code}: {stderr.strip()[-2000:]}")
    points = [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]
    episodes = [p["episodes"] for p in points]
    seconds = [p["seconds"] for p in points]
    steps = points[0]["steps"]
    all_fit, large_fit = _fit_exponent(episodes, seconds), _fit_exponent(episodes[1:], seconds[1:])
    ctx = dict(episodes=episodes, seconds=seconds, steps_per_s=[n * steps / s for n, s in zip(episodes, seconds)],
               workers=cfg.workers, threads_per_worker=cfg.threads_per_worker, shard_size=shard,
               controller=f"SPARC (paper score, alpha {setup.alpha}), MLP 64-64, exact QP")
    # memory: what one episode's summary holds, and what storing every step would need
    tiny = simulate(setup.scenario, setup.controller(), episodes=2, seed=0, record=2)
    summary_bytes = sum(getattr(tiny.summary, f).itemsize for f in EpisodeSummary.__dataclass_fields__)
    traj = tiny.trajectories
    step_bytes = sum(getattr(traj, f)[0, 0].nbytes for f in ("vehicle_position", "vehicle_velocity",
                                                             "agent_position", "control", "region_lower",
                                                             "region_upper"))
    peaks = [p["tree_peak_sum_bytes"] for p in points]
    mains = [p["main_peak_bytes"] for p in points]
    growth = (peaks[-1] - peaks[0]) / (episodes[-1] - episodes[0])
    limit = steps * 8  # less than one float64 per step of every episode
    return [
        figure("scaling_exponent", all_fit, "d log t / d log N", target="0.9 <= value <= 1.1",
               met=bool(0.9 <= all_fit <= 1.1), fitted_on=f"all {len(points)} points", **ctx),
        figure("scaling_exponent_large", large_fit, "d log t / d log N", compared_to="scaling_exponent",
               ratio=large_fit / all_fit, target="0.9 <= value <= 1.1", met=bool(0.9 <= large_fit <= 1.1),
               fitted_on=f"{len(points) - 1} largest points (smallest excluded: fixed start-up cost, one shard "
                         "keeps one worker busy)", **ctx),
        figure("scaling_peak_memory", peaks[-1] / GB, "GB", compared_to=f"peak at {episodes[0]} episodes",
               ratio=peaks[-1] / peaks[0],
               target=f"growth per episode <= {limit} B (one float64 per step; storing the trajectories "
                      f"would need {steps * step_bytes} B)", met=bool(growth <= limit),
               growth_bytes_per_episode=growth, summary_bytes_per_episode=summary_bytes,
               trajectory_bytes_per_episode=steps * step_bytes, at_episodes=episodes[-1],
               peaks_gb=[p / GB for p in peaks], main_process_peaks_gb=[m / GB for m in mains],
               worker_peaks_gb=[[d / GB for d in p["descendant_peak_bytes"]] for p in points],
               peak_reset=all(p["peak_reset"] for p in points),
               method="sum of VmHWM (kernel peak RSS) of the main process and its descendants, reset before "
                      "each episode count", workers=cfg.workers, shard_size=shard),
    ]


# ---------------------------------------------------------------------------------------------
# 6. compiled kernels, against the numpy code before them (benchmarks/_baseline.py)


def _pedestrian_states(episodes: int, agents: int, model: str, seed: int):
    """Vehicles and social-force pedestrians of the authors' scenario after 15 steps at speeds uniform
    in [0, 15] m/s: ``p, v_car: (episodes, 2)``, ``y, v: (episodes, N, 2)``."""
    from sparc.models.scenarios import AuthorsScenario

    scenario = AuthorsScenario(pedestrians=agents, pedestrian_model=model)
    rng = np.random.default_rng(seed)
    x, y, _ = scenario.sample_initial(episodes, rng)
    speed = rng.uniform(0.0, 15.0, (episodes, 1))
    agent, v = scenario.agent, scenario.agent.initial_state(y, rng)
    for _ in range(15):
        p, v_car = scenario.system.position(x), scenario.system.velocity(x, speed)
        v, _ = agent.step(p, v_car, y, v, rng)
        y, x = y + scenario.dt * v, x + scenario.dt * speed
    return scenario.system.position(x), scenario.system.velocity(x, speed), y, v


def _paired_times(calls, repeats: int) -> list[list[float]]:
    """Seconds of each callable, interleaved ``repeats`` times (the same load for each)."""
    times = [[] for _ in calls]
    for _ in range(repeats):
        for t, call in zip(times, calls):
            start = time.perf_counter()
            call()
            t.append(time.perf_counter() - start)
    return times


def bench_social_force(cfg: BenchConfig) -> list[dict]:
    """One step of both social-force models per pedestrian-step; the paper's against its numpy code."""
    import _baseline
    from sparc.models.social_force import ReleasedSocialForcePedestrian, SocialForcePedestrian

    old = _baseline.load_or_none("social_force")
    if old is None:
        log.warning("social_force: no git history to load the code of %s from; no before/after", _baseline.BASELINE)
    n, out = cfg.kernel_episodes, []
    for model, new_model, old_model in (("paper", SocialForcePedestrian(), old and old.SocialForcePedestrian()),
                                        ("released", ReleasedSocialForcePedestrian(), None)):
        for agents in cfg.kernel_counts:
            p, v_car, y, v = _pedestrian_states(n, agents, model, seed=agents)
            step = lambda m: m.step(p, v_car, y, v, np.random.default_rng(0))[0]  # noqa: E731
            step(new_model)  # compiled (or loaded from numba's cache) before timing
            calls = [lambda: step(new_model)] + ([lambda: step(old_model)] if old_model else [])
            times = _paired_times(calls, cfg.kernel_repeats)
            value = _median(times[0]) / (n * agents) * 1e6
            ctx = dict(episodes=n, pedestrians=agents, repeats=cfg.kernel_repeats, model=model, runs_s=times[0])
            if old_model is not None:
                before = _median(times[1]) / (n * agents) * 1e6
                ratios = [b / a for a, b in zip(*times)]
                new_v, old_v = step(new_model), step(old_model)  # hypot there, sqrt(x^2 + y^2) here
                ctx.update(before_us=before, ratios=ratios, max_relative_difference=float(
                    np.max(np.linalg.norm(new_v - old_v, axis=-1)
                           / np.maximum(np.linalg.norm(old_v, axis=-1), 1e-300))))
            target = dict(target="value <= 0.2 us per pedestrian-step at N = 9",
                          met=bool(value <= 0.2)) if agents == 9 else {}
            out.append(figure(f"social_force_step_{model}_n{agents}", value, "us/pedestrian-step",
                              compared_to=f"numpy code of {_baseline.BASELINE}" if old_model else None,
                              ratio=_median(ctx["ratios"]) if old_model else None, **target, **ctx,
                              states="authors' scenario after 15 steps at speeds uniform in [0, 15] m/s"))
    return out


def bench_path_filter(cfg: BenchConfig) -> list[dict]:
    """The path filter per episode-step on 15-step regions, against its numpy code: boxes of a
    constant-velocity forecast of the paper's social-force pedestrians, half-widths ``j dt (0.3,
    1.6)`` m (the size of a per-pedestrian calibration at alpha 0.15)."""
    import _baseline
    from sparc.models.scenarios import AuthorsScenario
    from sparc.regions import BoxRegion
    from sparc.safety import PathFilter

    old = _baseline.load_or_none("safety")
    if old is None:
        log.warning("path_filter: no git history to load the code of %s from; no before/after", _baseline.BASELINE)
    n, k, out = cfg.kernel_episodes, 15, []
    scenario = AuthorsScenario()
    lead = scenario.dt * np.arange(1, k + 1)
    targets = {1: 1.5, 3: 2.0}
    for agents in cfg.kernel_counts:
        p, _, y, v = _pedestrian_states(n, agents, "paper", seed=10 + agents)
        x = p[:, :1]
        centre = (y[:, :, None, :] + lead[:, None] * v[:, :, None, :]).reshape(n, agents * k, 2)
        region = BoxRegion(centre, np.tile(lead[:, None] * [0.3, 1.6], (agents, 1)))
        u_ref, lead_k = np.full((n, 1), scenario.reference_speed), np.tile(lead, agents)
        new_filter = PathFilter(system=scenario.system, d_safe=scenario.d_safe)
        a = new_filter(x, u_ref, region, lead_k)
        calls = [lambda: new_filter(x, u_ref, region, lead_k)]
        ctx = {}
        if old is not None:
            old_filter = old.PathFilter(system=scenario.system, d_safe=scenario.d_safe)
            b = old_filter(x, u_ref, region, lead_k)
            # the answer to the last bit; the clearance h (sqrt for hypot) to a few ulp of the distance
            ctx["identical"] = all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True)
                                   for f in a._fields if f != "h")
            distance = np.abs(b.h + scenario.d_safe)
            ctx["h_max_ulp"] = float(np.nanmax(np.abs(a.h - b.h) / np.spacing(np.maximum(distance, scenario.d_safe))))
            calls.append(lambda: old_filter(x, u_ref, region, lead_k))
        times = _paired_times(calls, cfg.kernel_repeats)
        value = _median(times[0]) / n * 1e6
        if old is not None:
            ctx.update(compared_to=f"numpy code of {_baseline.BASELINE}", before_us=_median(times[1]) / n * 1e6,
                       ratio=_median([o / m for m, o in zip(*times)]))
        target = (dict(target=f"value <= {targets[agents]} us per episode-step", met=bool(value <= targets[agents]))
                  if agents in targets else {})
        out.append(figure(f"path_filter_step_n{agents}", value, "us/episode-step", **target, **ctx,
                          infeasible_share=float(np.mean(~a.feasible)), episodes=n, pedestrians=agents,
                          boxes=agents * k, repeats=cfg.kernel_repeats, runs_s=times[0]))
    return out


# ---------------------------------------------------------------------------------------------


def _parse(argv):
    parser = argparse.ArgumentParser(prog="benchmarks/run.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks that everything runs (< 60 s)")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "latest.json", help="JSON file to write")
    parser.add_argument("--only", default=None, help=f"comma-separated groups: {', '.join(GROUPS)} (default: "
                        f"all but {', '.join(OPT_IN)})")
    parser.add_argument("--authors-repo", default=None,
                        help="a checkout of Yangming911/Conformal_Tube_MPC (with cvxpy and pandas installed): the "
                             "latency group times their controller beside ours")
    args = parser.parse_args(argv)
    groups = [g for g in GROUPS if g not in OPT_IN]
    if args.only is not None:
        groups = [g.strip() for g in args.only.split(",") if g.strip()]
        unknown = [g for g in groups if g not in GROUPS]
        if unknown or not groups:
            parser.error(f"unknown group(s) {unknown!r} in --only; choose from {', '.join(GROUPS)}")
    return args, groups


def _run_group(group: str, cfg: BenchConfig, state: dict) -> list[dict]:
    if group in ("throughput", "qp", "scaling") and "setup" not in state:
        state["setup"] = make_setup(cfg)
    if group == "throughput":
        pool = make_pool(cfg, state["setup"])
        try:
            return bench_throughput(cfg, state["setup"], pool)
        finally:  # idle workers would hold memory; the subprocess groups start their own
            if pool is not None:
                pool.shutdown()
    if group == "qp":
        return bench_qp(cfg, state["setup"])
    if group == "training":
        return bench_training(cfg)
    if group == "end_to_end":
        return bench_end_to_end(cfg)
    if group == "scaling":
        return bench_scaling(cfg, state["setup"])
    if group == "social_force":
        return bench_social_force(cfg)
    if group == "path_filter":
        return bench_path_filter(cfg)
    if group == "authors_full":
        return bench_authors_full(cfg)
    if group == "latency":
        from _latency import bench_latency

        return bench_latency(steps=cfg.latency_steps, authors_calls=cfg.latency_authors_calls,
                             authors_repo=cfg.authors_repo, figure=figure)
    if group == "crowd_latency":
        from _latency import bench_crowd_latency

        return bench_crowd_latency(steps=cfg.crowd_latency_steps, figure=figure)
    raise ValueError(f"unknown group {group!r}; choose one of {', '.join(GROUPS)}")


def _terminate(signum, frame):
    raise SystemExit(128 + signum)  # unwinds: pools shut down, subprocess groups stopped


def main(argv: list[str] | None = None) -> int:
    args, groups = _parse(argv)
    signal.signal(signal.SIGTERM, _terminate)
    logging.basicConfig(level=logging.INFO, format="benchmarks: %(message)s", stream=sys.stderr)
    import torch

    torch.set_num_threads(1)
    from sparc._io import write_json

    cfg = BenchConfig.quick_sizes() if args.quick else BenchConfig.full()
    cfg = dataclasses.replace(cfg, authors_repo=args.authors_repo)
    doc = {"quick": cfg.quick, "config": dataclasses.asdict(cfg), "machine": machine(), "figures": [], "errors": []}
    started, state = time.perf_counter(), {}
    for group in groups:
        log.info("%s ...", group)
        t0 = time.perf_counter()
        try:
            figures = _run_group(group, cfg, state)
        except Exception as exc:  # report it and go on with the other groups
            log.exception("%s failed", group)
            doc["errors"].append({"group": group, "error": f"{type(exc).__name__}: {exc}"})
            figures = []
        load = [round(x, 2) for x in os.getloadavg()]
        for fig in figures:
            fig["quick"] = cfg.quick
            fig["load_average_after"] = load  # 1, 5, 15 min: how busy the machine was
            print(json.dumps(fig), flush=True)
        doc["figures"] += figures
        doc["seconds"] = time.perf_counter() - started
        write_json(args.out, doc)
        log.info("%s done in %.1f s", group, time.perf_counter() - t0)
    log.info("all done in %.1f s; written to %s", time.perf_counter() - started, args.out)
    return 1 if doc["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
