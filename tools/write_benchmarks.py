"""Run `companion bench` and write BENCHMARKS.md from its measurements.

    python tools/write_benchmarks.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.bench import run_bench

ROOT = Path(__file__).resolve().parents[1]


def _numpy_rows(r: dict[str, Any]) -> list[str]:
    """The batched filter on the numpy forms of the kernels, beside the compiled one."""
    rows = []
    npf = r.get("batched_filter_numpy")
    if npf:
        ratio = npf["per_sample_us"] / r["batched_filter"]["per_sample_us"]
        rows.append(f"| the same on the numpy forms of the kernels (where they are not built) | | "
                    f"{npf['per_sample_us']:.3f} µs ({ratio:.1f}× the compiled) |")
    mis = r.get("batched_filter_misaligned")
    if mis:
        c, n = mis["compiled"], mis["numpy"]
        rows.append(f"| batched filter in process, misaligned layout, per sample: compiled / numpy forms | | "
                    f"{c['per_sample_us']:.3f} / {n['per_sample_us']:.3f} µs |")
    return rows


def render(r: dict[str, Any], quick: bool) -> str:
    m, rep, base, bat = r["machine"], r["replay"], r["filterpy_baseline"], r["batched_filter"]
    sp, mem = r["speedup_vs_filterpy"], r["memory"]
    lines = [
        "# Benchmarks",
        "",
        "Measured by `companion bench --json` (this file is written by `python tools/write_benchmarks.py`"
        + (" --quick: shortened runs" if quick else "") + ").",
        "",
        f"Machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, {m['platform']}."
        + _load(r),
        "Compiled kernels (`companion/estimator/_kernels.c`): "
        + ("built, in every figure below but the numpy-forms rows." if m.get("compiled_kernels")
           else "**not built**: every figure is of the numpy forms."),
        "One process, one core (numpy single-threaded for these small matrices). Every figure is this",
        "machine's; none was measured on a Raspberry Pi class computer, which is slower per core.",
        "",
        "## Replay",
        "",
        "| figure | target | measured |",
        "|---|---|---:|",
        f"| `{rep['command']}` on {rep['samples'] / 5000:g} s of 5 kHz data ({rep['samples']:,} samples), "
        f"whole process start to exit | ≥ 2,500,000 samples/s | {rep['samples_per_s']:,.0f} samples/s "
        f"({rep['wall_s']:.2f} s, {rep['realtime_factor']:.0f}× real time) |",
        f"| of which the filter itself | | {rep['filter_wall_s']:.2f} s |",
        f"| batched filter in process, per sample ({bat['kernels']}) | | {bat['per_sample_us']:.3f} µs |",
        *_numpy_rows(r),
        f"| filterpy `ExtendedKalmanFilter`, per sample, same model ({base['note']}) | | "
        f"{base['per_sample_us']:.1f} µs |",
        f"| speed-up over filterpy, filter only | ≥ 200× | {sp['filter_only']:.0f}× |",
        f"| speed-up over filterpy, end to end (our whole process vs. their loop alone) | | "
        f"{sp['end_to_end']:.0f}× |",
        f"| peak RSS of the replay process, {rep['samples'] / 5000:g} s | | {rep['peak_rss_mb']:.0f} MB |",
        f"| peak RSS, {mem['hours']:g} h at 5 kHz ({mem['samples']:,} samples; {mem['note']}) | ≤ 300 MB | "
        f"{mem['peak_rss_mb']:.0f} MB ({mem['samples_per_s']:,.0f} samples/s) |",
    ]
    lines += _layouts(r)
    lines += _startup(r)
    live = r.get("live")
    if live:
        lines += ["", "## Live loop", "", live["description"], "", "| figure | target | measured |",
                  "|---|---|---:|"]
        lines += [f"| {row['figure']} | {row['target']} | {row['measured']} |" for row in live["rows"]]
    lines += [
        "",
        "## How",
        "",
        "* Eleven kernels in C (`companion/estimator/_kernels.c`, built by `setup.py` where a compiler is;",
        "  optional) take the hot path; each has its numpy form beside it, which runs where they are not",
        "  built (`kernels.numpy_forms()`; the numpy-forms rows above), and tests hold the two equal to",
        "  rounding: the per-sample pass of `accumulate` (ω̂, the residual and each window's moment sums",
        "  in one pass), the windows' information from those sums (R and its inverse, Λ, η, ρ), the",
        "  centred slope ω̇ (a running sum restarted exactly every 64 outputs), the strapdown sums of",
        "  each window, the compressed-innovation gate, the per-window loop, the published bias offset",
        "  (I − E)⁻¹ ε with its covariance, and the residual-delay tracker's per-shift sums.",
        "* The per-window loop uses the structure of Φ = [[I, A], [0, D]] (D diagonal: ~3·(n−3)²",
        "  multiply-adds for Φ P Φᵀ, not 2n³) and takes each window's information as a factor",
        "  Λ = UᵀU, η = Uᵀv with U of 2k rows (docs/design.md §4.6): the update is a 6 × 6 Cholesky",
        "  whatever the number of states, instead of a d × d solve (d = 15, 33 with self-calibration).",
        "  What is left per window in Python is the chunk's batched numpy (Λ and η, the bias offset and",
        "  its covariance): a dozen operations per chunk of up to 256 windows.",
        "* Start-up: filterpy (which imports scipy.stats, 0.45 s) is imported only by the `paper` method",
        "  and the per-sample reference; the batched path uses its own `expm` for Van Loan",
        "  (`companion.estimator.kalman`, checked against scipy's in a test), so it imports no scipy.",
        "  A replay of an .npz imports neither the MAVLink dialect, pymavlink, scipy nor filterpy (a test",
        "  checks it). The dialect (all of common.xml, 1.8 MB of generated source) costs ~0.29 s when",
        "  compiled from source and ~0.02 s from its .pyc: `make install` compiles the package (an",
        "  editable install under PYTHONDONTWRITEBYTECODE would otherwise compile it on every start).",
        "  mavutil's import no longer loads pymavlink's MAVLink 1 bundle of every dialect nor the common",
        "  dialect as its global (43 ms → 13 ms); ours is its global. `companion run` keeps the cyclic",
        "  collector off over its imports and start-up (`companion.process.pause_gc`; the Service turns",
        "  it back on once ready, after freezing what start-up made): the collections the import-time",
        "  objects set off found next to nothing and cost ~30 ms (15 paired starts: 0.268 → 0.238 s).",
        "* Live loop: the link is drained once per tick (200 Hz deadline grid) rather than on every",
        "  datagram, the estimator advances on ticks where an output is due (at least once per filter",
        "  window), and ticks with nothing due are slept through: each wake-up costs CPU, and outputs",
        "  only leave on ticks anyway. `service.drain_on_arrival: true` and `service.skip_idle_ticks:",
        "  false` restore the wake-on-every-datagram loop (more CPU, same outputs). ODOMETRY runs at 25 Hz,",
        "  every other tick of the 50 Hz outputs (at 40 Hz it needed 40 more estimator advances a second).",
        "* Latency: when a tick's advance runs a filter window (two ticks in five), the tick drains the",
        "  link again after it and advances over what came in meanwhile (`service.drain_before_outputs`),",
        "  so the outputs carry the samples that arrived while the window ran: the window is not on their",
        "  latency path, which the ticks that ran one (before, about one in three) made the p99 of. The",
        "  outputs still carry every window complete at their newest sample (the estimate does not depend",
        "  on how the samples were chunked). The loop before woke 2 ms before each deadline to drain and",
        "  run the window then (`service.early_drain_s: 0.002`): the same latency for one wake-up more",
        "  per tick, which cost more CPU than its work (design §7.1 compares the loops).",
        "* Receiving: one `recvmmsg` takes every datagram waiting, with its sender and kernel stamp, and a",
        "  datagram that is one whole unsigned HIGHRES_IMU or ACCEL_ARRAY packet is decoded straight from",
        "  its bytes (`companion/mavlink/_fastrx.c`; its Python form `messages.decode_frame_py` and the C",
        "  one are property-tested against the parser and each other); pymavlink's parser and message",
        "  object cost ~3× the Python decode. Every other packet, and every packet on a signed link, goes",
        "  through the parser. The per-message clock models of both devices (1,500 messages a second) run",
        "  compiled (`companion/timing/_clockfast.c`: the sample counter, the clock map's window step, a",
        "  source clock's, the clock model's and the router's usual message; anything unusual goes to",
        "  their Python forms, held equal to the bit by tests/test_clock_cores.py), and so do the windows'",
        "  information from their moments and the delay tracker's sums (`_kernels.c`, to ~1e-11).",
        "  The drain hands each hot frame's sample straight to the router (`Link.dispatch`; the loop over",
        "  a receive batch compiled as `_fastrx.route_frames`: no tuple, list or Python step per",
        "  datagram), and the router's per-tick arrays are made from its lists by its compiled core.",
        "* Sending: the outputs of every tick are packed straight into their frames (`messages.pack_frame`,",
        "  the same bytes as pymavlink's, tested), without pymavlink's message object, and leave together",
        "  (`Link.together`): one datagram a tick on UDP, as PX4 and ArduPilot send theirs (each datagram",
        "  costs the sender ~10 µs of kernel time on loopback). On an ODOMETRY tick the rates and the",
        "  attitude (and GYRO_DRIFT_ESTIMATE) leave first and ODOMETRY, for the autopilot, is built after",
        "  them in a second datagram: its work is off their latency path (its own age is `odometry_age_ms`).",
        "* The attitude carried over the pending samples (each output tick) is one compiled call",
        "  (`_kernels.head_attitude`: the window sums, the bias-corrected rotation, the rate matrix and the",
        "  quaternion product that were five numpy and Python steps; held equal to them by a test).",
        "* Per filter window the live loop (one window at a time) pays fixed numpy costs that a replay",
        "  spreads over many windows: the compressed-innovation gate and the bias offset are compiled",
        "  (`_kernels.c`), the calibration check is fed once per 1 s block instead of once per window,",
        "  and the learned gyro errors are read once a second until they are said, not every window.",
        "  The calibration check's segment sums and its once-a-second test are compiled too",
        "  (`_kernels.c`: `leak_sums`, `leak_statistic`; it took ~10 % of a replay's filter in numpy).",
        "* Every advance puts a few ms of samples on the grid: its usual case (the new samples finite,",
        "  in order and after the last; a block's steps regular; the gyro interpolated as `np.interp`",
        "  does it) and the map of grid times to the flight controller's run compiled",
        "  (`companion/ingest/_gridfast.c`; the numpy code does every other case, the same blocks to",
        "  the bit, tests/test_grid_fast.py).",
        "* Why the live CPU is about twice the loop's own work: the `companion.loop_cost` row plays a",
        "  second run's recorded traffic (the measured run writes no tlog: a service writing one takes the",
        "  per-datagram receive path, not the batch receive and its compiled loop) through the same loop",
        "  in one process, with no simulator, no sockets",
        "  and nothing else running. Back to back it costs the first figure; sleeping between ticks as",
        "  the live loop does (the same ticks, windows and outputs) it costs the second, about what the",
        "  live service costs: every stage of the loop (receiving, estimator, outputs) about twice its",
        "  back-to-back CPU (`loop_cost` reports the split). The `wake_cost` row says why: on this virtual",
        "  machine work that stays in the caches costs the same after a 19 ms sleep, work that reads",
        "  across memory costs several times as much (the caches and the TLB are cold after the sleep:",
        "  the host runs other work meanwhile, and a TLB miss walks two levels of page tables), and the",
        "  loop's Python objects are spread over its heap. Huge pages take part of it out of the walk",
        "  (that row), but collapsing the service's own heap into them moved the live figure by less than",
        "  this host's run-to-run spread: not done. So ≤ 10 % live needs",
        "  the loop's own work (and the memory it touches) at ≤ ~4 % back to back: what is left is spread",
        "  over the filter's per-window work (in the live loop ~90 % of a window's cost is the numpy",
        "  around its kernels), the estimator's advance at every output tick, and the outputs (ODOMETRY",
        "  the largest), each 15–30 % of it.",
        "* The .npz is read in 50,000-row chunks straight from the zip member, so memory does not grow",
        "  with the recording's length; an uncompressed member is read with `readinto` into each chunk's",
        "  array (CRC-32 checked at its end), and a chunk's finite check is one sum unless it is not",
        "  finite.",
        "* One BLAS thread (`OPENBLAS_NUM_THREADS=1`, set by the package unless the environment sets a",
        "  thread count): OpenBLAS's own threads spun beside the filter for no wall time, doubling its CPU.",
        "",
        "Raw output:",
        "",
        "```json",
        json.dumps(r, indent=1),
        "```",
        "",
    ]
    return "\n".join(lines)


def _replay_row(label: str, rep: dict[str, Any], target: str) -> str:
    out = (f", {rep['output_updates']:,} updates written ({rep['output_mb']:.1f} MB)"
           if "output_updates" in rep else "")
    spread = ""
    if rep.get("runs", 1) > 1:
        lo, hi = rep["wall_s_min_max"]
        spread = f"; median of {rep['runs']} runs, {lo:.2f}–{hi:.2f} s"
    return (f"| {label} | `{rep['command']}` | {rep['samples'] / 5000:g} s ({rep['samples']:,}) | {target} | "
            f"{rep['samples_per_s']:,.0f} | {rep['wall_s']:.2f} s (filter {rep['filter_wall_s']:.2f} s{spread}){out} |")


def _layouts(r: dict[str, Any]) -> list[str]:
    """The replay on both layouts, whole process (older outputs without them: nothing)."""
    if "replay_misaligned" not in r or "replay_output" not in r:
        return []
    mis = r["replay_misaligned"]
    rows = [("seed", r["replay"], "≥ 2,500,000"), ("seed, estimate written", r["replay_output"], ""),
            (f"misaligned (`{mis['scenario']}`), estimate written", mis, "≥ 2,000,000")]
    for key, target in (("replay_misaligned_self_calibration", "≥ 1,000,000"),
                        ("replay_misaligned_no_gyro_errors", "")):
        if key in r:
            rows.append((f"misaligned, {r[key]['what']}, estimate written", r[key], target))
    return ["", "### Replay by layout", "",
            "Whole process, start to exit. The seed layout has its sensing axes on their baselines, so ω̇",
            "never enters; on the misaligned layout (config/layouts/misaligned.yaml, the acceptance's",
            "`aggressive_misaligned` scenario) the centred slope of the gyro enters every sample. The default",
            "filter carries the gyro error states (9 more states, docs/design.md §4.13); the last two rows show",
            "the misaligned replay with self-calibration added (18 more) and with the gyro error states off.", "",
            "| layout | command | data | target samples/s | samples/s | wall |", "|---|---|---:|---:|---:|---|",
            *(_replay_row(label, rep, target) for label, rep, target in rows)]


def _startup(r: dict[str, Any]) -> list[str]:
    st = r.get("startup")
    if not st:
        return []

    def fig(x: dict[str, Any]) -> str:
        if x["median_s"] is None:
            return "unknown (no /proc)"
        return f"{x['median_s']:.2f} s [{x['min_s']:.2f}–{x['max_s']:.2f}] over {x['starts']} starts"

    return ["", "## Start-up", "",
            "Process age (Linux /proc, 10 ms resolution) when the first sample reaches the filter (replay) or",
            "when the service is ready for it (run: config read, link open, estimator built and warmed up).",
            "", "| command | target | measured |", "|---|---|---:|",
            f"| `{st['replay']['command']}` | ≤ 0.3 s | {fig(st['replay'])} |",
            f"| `{st['run']['command']}` | ≤ 0.3 s | {fig(st['run'])} |"]


def _load(r: dict[str, Any]) -> str:
    before, after = r.get("load_average_before"), r.get("load_average_after")
    if before is None or after is None:
        return ""
    return (f" Load average (1, 5, 15 min) {', '.join(f'{x:.2f}' for x in before)} before the run, "
            f"{', '.join(f'{x:.2f}' for x in after)} after.")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-live", action="store_true")
    args = ap.parse_args()
    r = run_bench(quick=args.quick, live=not args.no_live, progress=True)
    (ROOT / "BENCHMARKS.md").write_text(render(r, args.quick), encoding="utf-8")
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
