"""The shipped model's claims on test traffic: the test sweep, and a summary with 95 % intervals over seeds.

    python -m model_export.claims --model onnx/pareto.onnx [--harness PATH] [--seeds 2001 2002 2003]
        [--demands 1200 1800 2400] [--duration 600] [--omegas 11] [--out results/claims]

For each demand and test seed (`select_checkpoint.TEST_SEEDS`, which nothing was chosen on) it runs
`sim-harness baselines` and `sim-harness eval` with the shield on and off, then compares, per demand:

- the performance end (the largest ω) against every baseline on mean travel time, and the emission end (ω = 0)
  on CO₂ per petrol trip: mean over seeds with a 95 % interval (Student t over seeds), and the paired
  difference per seed with its interval (the same traffic for both);
- the trade-off: the relative span of the front's ends in mean speed and petrol CO₂ rate, Spearman's ρ of
  speed and CO₂ against ω and the slope of `Δ_F` against ω (the harness's own fits, per seed);
- every ω in per-trip terms (mean travel time, CO₂ per petrol trip), paired with the baseline that emits least
  per petrol trip, so that a point inside the front shows where it beats the best baseline;
- collisions with the shield on and off, and served demand (trips completed, and planned for the baselines).

Every figure comes from the harness's reports (`report.json`, `baselines.json`); this module only runs the
harness and aggregates over seeds. When rerun, the baselines (which do not depend on the model) are reused, and
the harness reuses each finished evaluation job whose model digest, code and settings match. Writes
`claims.json` and `claims.md` (the tables for the docs) into `--out`.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from model_export import export, select_checkpoint, train

# Two-sided 95 % Student t quantiles by degrees of freedom (n - 1 seeds).
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


class ClaimsError(RuntimeError):
    """The sweep could not be run or read; the message says why."""


def interval(values: Sequence[float | None]) -> dict[str, float | int | None] | None:
    """Mean and 95 % half-width over seeds (half-width None with one value); None where a seed has no value
    (a measure of no trips: nothing finished in the run)."""
    if not values or any(v is None for v in values):
        return None
    numbers = [float(v) for v in values if v is not None]
    n = len(numbers)
    mean = sum(numbers) / n
    if n < 2 or n - 1 not in T95:
        return {"mean": mean, "half_width": None, "n": n}
    sd = math.sqrt(sum((v - mean) ** 2 for v in numbers) / (n - 1))
    return {"mean": mean, "half_width": T95[n - 1] * sd / math.sqrt(n), "n": n}


def run_harness(harness: Path, args: list[str], log: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as stream:
        completed = subprocess.run([str(harness), *args], stdin=subprocess.DEVNULL, stdout=stream,
                                   stderr=subprocess.STDOUT, check=False)
    if completed.returncode != 0:
        tail = log.read_text(errors="replace")[-1500:]
        raise ClaimsError(f"sim-harness {' '.join(args)} failed (exit {completed.returncode}):\n{tail}")


def sweep(args: argparse.Namespace, harness: Path) -> None:
    for demand in args.demands:
        for seed in args.seeds:
            where = args.out / f"demand{demand:g}" / f"seed{seed}"
            baselines = where / "baselines" / "baselines.json"
            if not baselines.is_file():
                run_harness(harness, ["baselines", "--demand", f"{demand:g}", "--seed", str(seed), "--duration",
                                      f"{args.duration:g}", "--fcfs-no-shield", "--out", str(baselines.parent)],
                            where / "baselines.log")
            for shield in ("on", "off"):
                # Always through the harness: it reuses a finished job only when the model's digest, the code
                # and the settings match, so a new model never inherits the last one's reports.
                out = where / f"shield-{shield}"
                run_harness(harness, ["eval", "--model", str(args.model), "--scenario", "paper", "--demand",
                                      f"{demand:g}", "--seed", str(seed), "--duration", f"{args.duration:g}",
                                      "--omegas", str(args.omegas), "--shield", shield, "--sumo", args.sumo,
                                      "--baselines", str(baselines), "--out", str(out)],
                            where / f"eval-shield-{shield}.log")
            print(f"[claims] {demand:g} veh/h, seed {seed}: done", file=sys.stderr)


def difference(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ClaimsError(f"{path} not found: run the sweep first") from None


def summarise_demand(args: argparse.Namespace, demand: float) -> dict[str, Any]:
    on, off, base = [], [], []
    for seed in args.seeds:
        where = args.out / f"demand{demand:g}" / f"seed{seed}"
        on.append(read_json(where / "shield-on" / "report.json"))
        off.append(read_json(where / "shield-off" / "report.json"))
        base.append({row["name"]: row for row in read_json(where / "baselines" / "baselines.json")})

    # Each seed's records by ω: its first is the emission end, its last the performance end.
    by_omega = [sorted(r["records"], key=lambda r: r["omega"]) for r in on]
    emission = [records[0] for records in by_omega]
    performance = [records[-1] for records in by_omega]
    names = [name for name in base[0] if all(name in b for b in base) and not name.endswith("_no_shield")]
    comparisons = []
    for name in names:
        rows = [b[name] for b in base]
        tt = [r["mean_travel_time_s"] for r in rows]
        co2 = [r["co2_per_petrol_trip_g"] for r in rows]
        comparisons.append({
            "baseline": name,
            "mean_travel_time_s": interval(tt),
            "co2_per_petrol_trip_g": interval(co2),
            "trips": interval([float(r["trips"]) for r in rows]),
            "planned": interval([r.get("planned") for r in rows]),
            "collisions": sum(int(r["collisions"]) for r in rows),
            # Paired over seeds: policy minus baseline on the same traffic (negative: the policy is better).
            "travel_time_difference_s": interval([difference(p["mean_travel_time_s"], t)
                                                  for p, t in zip(performance, tt, strict=True)]),
            "co2_difference_g": interval([difference(e["co2_per_petrol_trip_g"], c)
                                          for e, c in zip(emission, co2, strict=True)]),
        })

    # Every ω in per-trip terms, paired with the baseline that emits least per petrol trip (chosen on the
    # baselines' own figures): where on the front a policy is cleaner or quicker per trip than the best of them.
    cleanest = min(comparisons, key=lambda c: math.inf if c["co2_per_petrol_trip_g"] is None
                   else c["co2_per_petrol_trip_g"]["mean"])["baseline"] if comparisons else None
    per_omega = []
    against = [b[cleanest] for b in base] if cleanest is not None else []
    for at in zip(*by_omega, strict=True):  # one ω: its record at every seed
        row: dict[str, Any] = {"omega": at[0]["omega"],
                               "mean_travel_time_s": interval([a["mean_travel_time_s"] for a in at]),
                               "co2_per_petrol_trip_g": interval([a["co2_per_petrol_trip_g"] for a in at])}
        if cleanest is not None:
            row["against"] = cleanest
            row["travel_time_difference_s"] = interval([difference(a["mean_travel_time_s"], r["mean_travel_time_s"])
                                                        for a, r in zip(at, against, strict=True)])
            row["co2_difference_g"] = interval([difference(a["co2_per_petrol_trip_g"], r["co2_per_petrol_trip_g"])
                                                for a, r in zip(at, against, strict=True)])
        per_omega.append(row)

    def span(key: str) -> list[float | None]:
        return [None if e[key] is None or p[key] is None or not e[key] else abs(p[key] - e[key]) / e[key]
                for e, p in zip(emission, performance, strict=True)]

    def of(records: list[dict[str, Any]], key: str) -> dict[str, Any] | None:
        return interval([r[key] for r in records])

    def offered(records: list[dict[str, Any]]) -> dict[str, Any] | None:
        """The vehicles offered to the policy (reports of harnesses that do not count them: None)."""
        counts = [r.get("served", {}).get("offered") for r in records]
        return None if any(c is None for c in counts) else interval([float(c) for c in counts])

    return {
        "demand_veh_h": demand,
        "seeds": list(args.seeds),
        "performance_end": {
            "omega": performance[0]["omega"],
            "mean_travel_time_s": of(performance, "mean_travel_time_s"),
            "mean_speed_mps": of(performance, "mean_speed_mps"),
            "trips": of(performance, "trips"),
            "offered": offered(performance),
        },
        "emission_end": {
            "omega": emission[0]["omega"],
            "co2_per_petrol_trip_g": of(emission, "co2_per_petrol_trip_g"),
            "mean_petrol_co2_g_s": of(emission, "mean_petrol_co2_g_s"),
            "trips": of(emission, "trips"),
            "offered": offered(emission),
        },
        "baselines": comparisons,
        "per_omega": per_omega,
        "trade_off": {
            "speed_span": interval(span("mean_speed_mps")),
            "co2_rate_span": interval(span("mean_petrol_co2_g_s")),
            "spearman_speed_omega": interval([r["fits"].get("spearman_speed_omega") for r in on]),
            "spearman_co2_omega": interval([r["fits"].get("spearman_co2_omega") for r in on]),
            "fairness_slope_s": interval([(r["fits"].get("fairness_vs_omega") or {}).get("slope") for r in on]),
            "hypervolume": interval([r["fronts"]["paper"]["hypervolume"] for r in on]),
        },
        "collisions_shield_on": sum(sum(int(x["collisions"]) for x in r["records"]) for r in on),
        "collisions_shield_off": sum(sum(int(x["collisions"]) for x in r["records"]) for r in off),
    }


def claims_of(summary: dict[str, Any]) -> list[tuple[str, bool | None, str]]:
    """The issue's claims at one demand as (claim, holds, evidence); holds is None where a figure is missing
    (no finished trip in some run)."""
    result: list[tuple[str, bool | None, str]] = []

    def below_zero(claim: str, i: dict[str, Any] | None, unit: str) -> None:
        if i is None:
            result.append((claim, None, "not measured (no finished trips in a run)"))
            return
        hw = i["half_width"] or 0.0
        result.append((claim, i["mean"] + hw < 0, f"{i['mean']:+.2f} ± {hw:.2f} {unit}"))

    def at_least(claim: str, i: dict[str, Any] | None, bound: float, text: str) -> None:
        if i is None:
            result.append((claim, None, "not measured"))
        else:
            result.append((claim, i["mean"] >= bound, text.format(i["mean"])))

    for b in summary["baselines"]:
        below_zero(f"performance end quicker than {b['baseline']}", b["travel_time_difference_s"], "s")
        below_zero(f"emission end cleaner than {b['baseline']}", b["co2_difference_g"], "g")
    t = summary["trade_off"]
    at_least("ends differ by >= 5 % in mean speed", t["speed_span"], 0.05, "{:.1%}")
    at_least("ends differ by >= 10 % in petrol CO2 rate", t["co2_rate_span"], 0.10, "{:.1%}")
    at_least("speed rises with omega (rho >= 0.9)", t["spearman_speed_omega"], 0.9, "rho {:.2f}")
    at_least("CO2 rises with omega (rho >= 0.9)", t["spearman_co2_omega"], 0.9, "rho {:.2f}")
    slope = t["fairness_slope_s"]
    result.append(("Delta_F falls with omega", None if slope is None else slope["mean"] < 0,
                   "not measured" if slope is None else f"slope {slope['mean']:+.3f} s per unit omega"))
    result.append(("0 collisions with the shield", summary["collisions_shield_on"] == 0,
                   f"{summary['collisions_shield_on']} (without: {summary['collisions_shield_off']})"))
    return result


def markdown(summaries: list[dict[str, Any]]) -> str:
    def fmt(i: dict[str, Any] | None, digits: int = 2) -> str:
        if i is None:
            return "n/a"
        hw = i["half_width"]
        return f"{i['mean']:.{digits}f}" + (f" ± {hw:.{digits}f}" if hw is not None else "")

    def served(end: dict[str, Any]) -> str:
        offered = end.get("offered")
        return fmt(end["trips"], 0) + ("" if offered is None else f" / {fmt(offered, 0)}")

    lines = []
    for s in summaries:
        p, e = s["performance_end"], s["emission_end"]
        lines += [f"### {s['demand_veh_h']:g} veh/h (seeds {', '.join(map(str, s['seeds']))})", "",
                  "| controller | mean travel time (s) | CO₂ per petrol trip (g) | trips / offered | collisions |",
                  "|---|---:|---:|---:|---:|",
                  f"| policy, performance end (ω = {p['omega']:g}) | **{fmt(p['mean_travel_time_s'])}** | | "
                  f"{served(p)} | {s['collisions_shield_on']} (shield on, all ω) |",
                  f"| policy, emission end (ω = {e['omega']:g}) | | **{fmt(e['co2_per_petrol_trip_g'])}** | "
                  f"{served(e)} | |"]
        for b in s["baselines"]:
            lines.append(f"| {b['baseline']} | {fmt(b['mean_travel_time_s'])} | {fmt(b['co2_per_petrol_trip_g'])} | "
                         f"{fmt(b['trips'], 0)} / {fmt(b['planned'], 0)} | {b['collisions']} |")
        if s["per_omega"] and "against" in s["per_omega"][0]:
            against = s["per_omega"][0]["against"]
            lines += ["", f"Every ω per trip, and paired against {against} (the baseline with the least CO₂ per "
                      "petrol trip; negative: the policy is quicker or cleaner):", "",
                      "| ω | mean travel time (s) | CO₂ per petrol trip (g) | travel time difference (s) | "
                      "CO₂ difference (g) |", "|---:|---:|---:|---:|---:|"]
            lines += [f"| {row['omega']:.1f} | {fmt(row['mean_travel_time_s'])} | "
                      f"{fmt(row['co2_per_petrol_trip_g'])} | {fmt(row['travel_time_difference_s'])} | "
                      f"{fmt(row['co2_difference_g'])} |"
                      for row in s["per_omega"]]
        lines += ["", "| claim | holds | evidence (mean ± 95 % interval over seeds) |", "|---|---|---|"]
        verdict = {True: "yes", False: "**no**", None: "n/a"}
        lines += [f"| {claim} | {verdict[ok]} | {evidence} |" for claim, ok, evidence in claims_of(s)]
        lines.append("")
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m model_export.claims", description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("onnx/pareto.onnx"))
    parser.add_argument("--harness", type=Path, default=None)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(select_checkpoint.TEST_SEEDS))
    parser.add_argument("--demands", type=float, nargs="+", default=[1200.0, 1800.0, 2400.0])
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--omegas", type=int, default=11)
    parser.add_argument("--sumo", choices=("traci", "libsumo"), default="libsumo")
    parser.add_argument("--summary-only", action="store_true", help="summarise a finished sweep, run nothing")
    parser.add_argument("--out", type=Path, default=Path("results/claims"))
    args = parser.parse_args(argv)
    if not args.seeds or not args.demands or args.omegas < 2 or not args.duration > 0:
        parser.error("needs seeds, demands, --omegas >= 2 and a positive --duration")
    if any(not (math.isfinite(d) and d > 0) for d in args.demands):
        parser.error(f"--demands must be positive numbers of vehicles per hour, got {args.demands}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if not args.summary_only:
            sweep(args, train.resolve_harness(args.harness))
        summaries = [summarise_demand(args, demand) for demand in args.demands]
    except (ClaimsError, train.TrainError) as error:
        raise SystemExit(f"model_export.claims: error: {error}") from None
    export.atomic_write_bytes(args.out / "claims.json", (json.dumps(summaries, indent=2) + "\n").encode())
    text = markdown(summaries)
    export.atomic_write_bytes(args.out / "claims.md", text.encode())
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
