"""Issue 6's scaling figure: how the RSU's cost grows with vehicles (N = 1…32) and with demand.

    python -m model_export.bench_scaling --criterion target/criterion --runs results/bench-scaling \
        --out results/bench-scaling

Reads what `scripts/bench-scaling.sh` measured (it runs this at the end):

- per-step native inference at every N, from criterion's `per_step_recorded` / `per_step_complete` groups
  (`benches/inference.rs`: recorded paper-scenario graphs, and the complete graph on the same vehicles);
- one `sim-harness run` per demand (`DIR/d<veh_per_h>/run.json` and `steps.csv`, SUMO over TraCI; and, where
  present, `DIR/libsumo/d<veh_per_h>/` for `--sumo libsumo`): closed-loop steps per second, and the RSU's
  decision time per step (`decision_us`: graph, inference, shield, advisories).

Writes `scaling.svg` (two panels) and `scaling.md` (the same numbers as a table). Nothing is computed here but
means and ratios of those measurements.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from model_export.export import atomic_write_bytes

GROUPS = {"per_step_recorded": "recorded paper-scenario graphs", "per_step_complete": "complete graph"}


COUPLINGS = {"traci": "sim-harness run (TraCI), native, shield on",
             "libsumo": "sim-harness run --sumo libsumo, native, shield on"}


@dataclass(frozen=True)
class DemandRun:
    demand: int
    coupling: str
    steps: int
    wall_s: float
    mean_vehicles: float
    mean_decision_us: float
    p99_decision_us: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s


def criterion_curve(criterion: Path, group: str) -> dict[int, float]:
    """N -> mean time per call in µs, for every N criterion measured in `group` (function `native`)."""
    base = criterion / group / "native"
    if not base.is_dir():
        raise SystemExit(f"bench_scaling: {base} missing: run `cargo bench -p rsu-runtime --features std --bench "
                         f"inference -- per_step` first")
    curve = {}
    for estimates in base.glob("*/new/estimates.json"):
        n = int(estimates.parent.parent.name)
        curve[n] = json.loads(estimates.read_text())["mean"]["point_estimate"] / 1e3
    return dict(sorted(curve.items()))


def demand_run(directory: Path, coupling: str) -> DemandRun:
    run = json.loads((directory / "run.json").read_text())
    with open(directory / "steps.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    if not rows or "decision_us" not in rows[0]:
        raise SystemExit(f"bench_scaling: {directory}/steps.csv has no decision_us column (an older harness?)")
    decisions = sorted(float(r["decision_us"]) for r in rows)
    return DemandRun(
        demand=int(directory.name.removeprefix("d")),
        coupling=coupling,
        steps=int(run["steps"]),
        wall_s=float(run["wall_s"]),
        mean_vehicles=statistics.fmean(int(r["vehicles"]) for r in rows),
        mean_decision_us=statistics.fmean(decisions),
        p99_decision_us=decisions[min(len(decisions) - 1, math.ceil(0.99 * len(decisions)) - 1)],
    )


# ----- the figure: two line panels, hand-written SVG (no plotting dependency) ----------------------------------

WIDTH, HEIGHT, PANEL_W, PANEL_H, MARGIN = 920, 410, 360, 260, 70
COLOURS = ("#1f77b4", "#d62728", "#2ca02c")


def _ticks(high: float) -> list[float]:
    """About five round ticks from 0 to at least `high`."""
    step = 10 ** math.floor(math.log10(max(high, 1e-9) / 5))
    for factor in (1, 2, 5, 10):
        if high / (step * factor) <= 6:
            step *= factor
            break
    return [step * i for i in range(math.ceil(high / step) + 1)]


def _panel(x0: float, title: str, x_label: str, y_label: str, series: list[tuple[str, list[tuple[float, float]]]],
           x_max: float) -> list[str]:
    y_ticks = _ticks(max(y for _, points in series for _, y in points))
    x_ticks = _ticks(x_max)
    y_top, x_top = y_ticks[-1], x_ticks[-1]
    top = 50

    def sx(x: float) -> float:
        return x0 + PANEL_W * x / x_top

    def sy(y: float) -> float:
        return top + PANEL_H * (1 - y / y_top)

    parts = [f'<text x="{x0 + PANEL_W / 2}" y="{top - 18}" text-anchor="middle" font-weight="bold">{title}</text>',
             f'<rect x="{x0}" y="{top}" width="{PANEL_W}" height="{PANEL_H}" fill="none" stroke="#444"/>']
    for y in y_ticks:
        parts.append(f'<line x1="{x0}" x2="{x0 + PANEL_W}" y1="{sy(y):.1f}" y2="{sy(y):.1f}" stroke="#ddd"/>')
        parts.append(f'<text x="{x0 - 6}" y="{sy(y) + 4:.1f}" text-anchor="end">{y:g}</text>')
    for x in x_ticks:
        parts.append(f'<text x="{sx(x):.1f}" y="{top + PANEL_H + 16}" text-anchor="middle">{x:g}</text>')
    parts.append(f'<text x="{x0 + PANEL_W / 2}" y="{top + PANEL_H + 36}" text-anchor="middle">{x_label}</text>')
    parts.append(f'<text transform="translate({x0 - 48},{top + PANEL_H / 2}) rotate(-90)" '
                 f'text-anchor="middle">{y_label}</text>')
    for k, (name, points) in enumerate(series):
        colour = COLOURS[k % len(COLOURS)]
        path = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in points)
        parts.append(f'<polyline points="{path}" fill="none" stroke="{colour}" stroke-width="2"/>')
        parts += [f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="3" fill="{colour}"/>' for x, y in points]
        # Below the axis label: inside the panel a legend would cover the curves' high points.
        parts.append(f'<text x="{x0}" y="{top + PANEL_H + 58 + 16 * k}" fill="{colour}">{name}</text>')
    return parts


def svg(curves: dict[str, dict[int, float]], runs: Sequence[DemandRun]) -> str:
    left = _panel(MARGIN, "native inference per step", "vehicles N", "µs per decision",
                  [(GROUPS[g], [(float(n), t) for n, t in curve.items()]) for g, curve in curves.items()],
                  x_max=max(max(c) for c in curves.values()))
    right = _panel(MARGIN + PANEL_W + 120, "closed loop in SUMO (paper scenario)", "demand, veh/h",
                   "steps per second",
                   [(label, [(float(r.demand), r.steps_per_s) for r in runs if r.coupling == coupling])
                    for coupling, label in COUPLINGS.items() if any(r.coupling == coupling for r in runs)],
                   x_max=max(r.demand for r in runs))
    body = "\n".join(left + right)
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{HEIGHT}" '
            f'font-family="sans-serif" font-size="12">\n<rect width="100%" height="100%" fill="white"/>\n'
            f"{body}\n</svg>\n")


def table(curves: dict[str, dict[int, float]], runs: Sequence[DemandRun]) -> str:
    sizes = sorted(set().union(*curves.values()))
    shown = [n for n in sizes if n in (1, 2, 4, 8, 12, 16, 20, 24, 28, 32)]
    lines = ["| N | " + " | ".join(str(n) for n in shown) + " |", "|---|" + "---:|" * len(shown)]
    for group, curve in curves.items():
        lines.append(f"| {GROUPS[group]}, µs | " + " | ".join(f"{curve[n]:.1f}" for n in shown) + " |")
    lines += ["", "| demand | SUMO coupling | steps | wall | steps/s | mean vehicles | decision mean | decision p99 |",
              "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in runs:
        lines.append(f"| {r.demand} veh/h | {r.coupling} | {r.steps} | {r.wall_s:.1f} s | {r.steps_per_s:.0f} | "
                     f"{r.mean_vehicles:.1f} | {r.mean_decision_us:.1f} µs | {r.p99_decision_us:.1f} µs |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--criterion", type=Path, default=Path("target/criterion"))
    parser.add_argument("--runs", type=Path, required=True, help="folder with one d<veh_per_h>/ run per demand")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    curves = {group: criterion_curve(args.criterion, group) for group in GROUPS}
    runs = []
    for coupling, folder in (("traci", args.runs), ("libsumo", args.runs / "libsumo")):
        run_dirs = sorted((d for d in folder.glob("d*") if (d / "run.json").is_file()),
                          key=lambda d: int(d.name.removeprefix("d")))
        runs += [demand_run(d, coupling) for d in run_dirs]
    if not runs:
        raise SystemExit(f"bench_scaling: no d<veh_per_h>/run.json under {args.runs}")
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / "scaling.svg", svg(curves, runs).encode())
    text = table(curves, runs)
    atomic_write_bytes(args.out / "scaling.md", text.encode())
    print(text, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
