"""The closed-loop peer of `sim-harness run`: the same SUMO run driven from Python (TraCI + onnxruntime).

    .venv/bin/python sim-harness/bench/python_traci_loop.py --config DIR/sumo/paper.sumocfg \
        --model onnx/pareto.onnx [--omega 0.5] [--steps N]

Benchmark only, not product code: it shows what the Rust harness's speed is worth against the usual way of
writing such a loop. It runs the SUMO configuration a `sim-harness run --out DIR` wrote (same network, demand
and SUMO seed) and does each step's work the way a Python loop would:

- `traci.simulationStep()`, one junction context subscription (the seven vehicle variables the harness reads),
  the departed and arrived ids asked each step, speed mode 32 for departed vehicles;
- a typed graph in numpy: nodes `[s, v, ã, k]`, same-lane leader → follower edges, crossing edges both ways
  between vehicles of conflicting movements that have not cleared the junction, `[1/d, χ/π]` features in the
  receiver's frame; the rules are a simplified, vectorised form of `rsu_runtime::graph` (approximate conflict
  table, no merge bookkeeping), so the graph costs about what the real one would, not more;
- the dense contract tensors and one onnxruntime call (one thread, the same ONNX file);
- `setSpeed(v + a·dt)` per controlled vehicle.

It has no shield and no postcard encode/decode of reports, so it does *less* work than the harness. It prints one
JSON line: steps, wall time, steps/s and the share of time in TraCI, graph building, inference and actuation.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import traci
import traci.constants as tc

N_MAX = 32
RELATIONS = 8
DT_S = 0.1
POSITION_SCALE_M = 100.0
ACCEL_SCALE = 5.0
CENTRE = "C"
APPROACHES = ("S", "E", "N", "W")  # counter-clockwise, as the scenario's routes
# The variables `sim-harness run` subscribes (its REPORTED_VARS): route and type are asked once per vehicle at
# departure, the road is the lane id's prefix.
VEHICLE_VARS = [
    tc.VAR_SPEED, tc.VAR_ACCELERATION, tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_LANEPOSITION, tc.VAR_LANE_ID,
    tc.VAR_CO2EMISSION,
]
CLEARED_M = 15.0
"""A vehicle this far past its stop line has left the conflict area (junction half-size 7.2 m plus a car)."""


def movement_conflicts() -> np.ndarray:
    """12 × 12 conflict table of the movements `origin → destination` (index 3·approach + turn).

    Turn 0 = right, 1 = straight, 2 = left. Movements from one approach share a lane (same-lane rules apply);
    two right turns never meet; everything else is taken as conflicting (simplified: a few straight/right
    pairs that do not meet in the real map count here, which only adds edges).
    """
    table = np.zeros((12, 12), bool)
    for a in range(12):
        for b in range(12):
            if a // 3 != b // 3 and not (a % 3 == 0 and b % 3 == 0):
                table[a, b] = True
    return table


def movement_of(route_edges: tuple[str, ...]) -> int:
    """Movement index of a route `X2C C2Y`."""
    origin = APPROACHES.index(route_edges[0][0])
    destination = APPROACHES.index(route_edges[-1][-1])
    turn = (destination - origin - 1) % 4  # S→E is a right turn (counter-clockwise order)
    return 3 * origin + min(turn, 2)


class Loop:
    def __init__(self, model: Path, omega: float, approach_m: float, speed_limit: float) -> None:
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
        self.omega = np.array([[omega]], np.float32)
        self.approach_m = approach_m
        self.speed_limit = speed_limit
        self.conflicts = movement_conflicts()
        self.movement: dict[str, int] = {}
        self.electric: dict[str, bool] = {}
        self.adjacency = np.zeros((1, RELATIONS, N_MAX, N_MAX), np.float32)
        self.edge_features = np.zeros((1, N_MAX, N_MAX, 2), np.float32)
        self.timing = {"traci": 0.0, "graph": 0.0, "inference": 0.0, "actuation": 0.0}

    def step(self) -> int:
        t0 = time.perf_counter()
        traci.simulationStep()
        for vid in traci.simulation.getDepartedIDList():
            traci.vehicle.setSpeedMode(vid, 32)
            traci.vehicle.setLaneChangeMode(vid, 0)
            self.movement[vid] = movement_of(traci.vehicle.getRoute(vid))
            self.electric[vid] = traci.vehicle.getTypeID(vid) == "electric"
        for vid in traci.simulation.getArrivedIDList():
            self.movement.pop(vid, None)
            self.electric.pop(vid, None)
        context = traci.junction.getContextSubscriptionResults(CENTRE) or {}
        t1 = time.perf_counter()

        ids = sorted(context)
        s = np.empty(len(ids))
        for i, vid in enumerate(ids):
            values = context[vid]
            road, lane_pos = values[tc.VAR_LANE_ID].rpartition("_")[0], values[tc.VAR_LANEPOSITION]
            if road.startswith(":"):
                s[i] = lane_pos
            elif road.endswith("2C"):
                s[i] = lane_pos - self.approach_m
            else:
                s[i] = lane_pos + 2 * 7.2
        chosen = np.argsort(np.abs(s), kind="stable")[:N_MAX]
        chosen.sort()
        n = len(chosen)
        sel = [ids[i] for i in chosen]
        vals = [context[v] for v in sel]
        speed = np.array([v[tc.VAR_SPEED] for v in vals])
        accel = np.array([v[tc.VAR_ACCELERATION] for v in vals])
        xy = np.array([v[tc.VAR_POSITION] for v in vals]).reshape(n, 2)
        heading = np.radians(90.0 - np.array([v[tc.VAR_ANGLE] for v in vals]))  # SUMO: clockwise from north
        electric = np.array([self.electric.get(v, False) for v in sel], np.float32)
        lanes = [v[tc.VAR_LANE_ID] for v in vals]
        move = np.array([self.movement.get(v, 0) for v in sel], np.int64)
        s_sel = s[chosen]

        nodes = np.zeros((1, N_MAX, 4), np.float32)
        nodes[0, :n, 0] = s_sel / POSITION_SCALE_M
        nodes[0, :n, 1] = speed / self.speed_limit
        nodes[0, :n, 2] = np.clip(accel / ACCEL_SCALE, -1, 1)
        nodes[0, :n, 3] = electric
        mask = np.zeros((1, N_MAX), np.float32)
        mask[0, :n] = 1.0

        # Crossing: conflicting movements, neither cleared; same lane: consecutive vehicles on one lane.
        active = s_sel < CLEARED_M
        crossing = self.conflicts[move[:, None], move[None, :]] & active[:, None] & active[None, :]
        same_lane = np.zeros((n, n), bool)  # [target, source]
        by_lane: dict[str, list[int]] = {}
        for i, lane in enumerate(lanes):
            by_lane.setdefault(lane, []).append(i)
        for members in by_lane.values():
            order = sorted(members, key=lambda i: s_sel[i])
            for follower, leader in zip(order, order[1:]):
                same_lane[follower, leader] = True
        crossing &= ~same_lane & ~same_lane.T
        fuel = 2 * electric.astype(int)[None, :] + electric.astype(int)[:, None]  # 2·k(source) + k(target)
        self.adjacency.fill(0.0)
        self.edge_features.fill(0.0)
        for kind, links in ((0, same_lane), (1, crossing)):
            targets, sources = np.nonzero(links)
            self.adjacency[0, 4 * kind + fuel[targets, sources], targets, sources] = 1.0
        targets, sources = np.nonzero(same_lane | crossing)
        delta = xy[sources] - xy[targets]
        cos, sin = np.cos(heading[targets]), np.sin(heading[targets])
        along = cos * delta[:, 0] + sin * delta[:, 1]
        across = -sin * delta[:, 0] + cos * delta[:, 1]
        inv_d = 1.0 / np.sqrt(along**2 / 2.5**2 + across**2 + 0.01)
        chi = np.angle(np.exp(1j * (np.arctan2(delta[:, 1], delta[:, 0]) - heading[targets]))) / math.pi
        self.edge_features[0, targets, sources, 0] = inv_d
        self.edge_features[0, targets, sources, 1] = chi
        t2 = time.perf_counter()

        (acceleration,) = self.session.run(None, {
            "node_features": nodes, "node_mask": mask, "adjacency": self.adjacency,
            "edge_features": self.edge_features, "omega": self.omega,
        })
        t3 = time.perf_counter()
        for i, vid in enumerate(sel):
            traci.vehicle.setSpeed(vid, max(0.0, float(speed[i] + acceleration[0, i] * DT_S)))
        t4 = time.perf_counter()
        for key, dt in zip(self.timing, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            self.timing[key] += dt
        return n


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, required=True, help="a .sumocfg written by `sim-harness run`")
    parser.add_argument("--model", type=Path, default=Path("onnx/pareto.onnx"))
    parser.add_argument("--omega", type=float, default=0.5)
    parser.add_argument("--steps", type=int, default=0, help="0 = the configuration's whole duration")
    parser.add_argument("--approach-m", type=float, default=100.0)
    parser.add_argument("--speed-limit", type=float, default=13.89)
    args = parser.parse_args()
    if not args.config.is_file():
        sys.exit(f"error: no SUMO configuration at {args.config} (run `sim-harness run --out DIR` first)")
    sumo = shutil.which("sumo") or str(Path(sys.executable).parent / "sumo")
    loop = Loop(args.model, args.omega, args.approach_m, args.speed_limit)
    traci.start([sumo, "-c", str(args.config), "--no-step-log", "true", "--duration-log.disable", "true"])
    traci.junction.subscribeContext(CENTRE, tc.CMD_GET_VEHICLE_VARIABLE, 1000.0, VEHICLE_VARS)
    end_s = traci.simulation.getEndTime()
    steps_total = args.steps or round(end_s / DT_S)
    start = time.perf_counter()
    steps = 0
    vehicles = 0
    while steps < steps_total and traci.simulation.getMinExpectedNumber() > 0:
        vehicles += loop.step()
        steps += 1
    wall = time.perf_counter() - start
    traci.close()
    print(json.dumps({
        "loop": "python (traci + onnxruntime)", "steps": steps, "wall_s": round(wall, 3),
        "steps_per_s": round(steps / wall, 1), "mean_vehicles": round(vehicles / max(steps, 1), 2),
        "share": {k: round(v / wall, 3) for k, v in loop.timing.items()},
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
