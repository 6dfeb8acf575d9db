"""Client of `sim-harness serve --stdio` (sim-harness/PROTOCOL.md, protocol version 1).

`ServeClient` starts the harness as a child process and drives its closed loop: the real SUMO, the RSU's
decoder, graph builder, shield and reward terms, with the learner's accelerations in the policy slot.

    with ServeClient("target/release/sim-harness") as client:
        obs = client.reset("reference", seed=1, omega=0.5, duration_s=0.0, shield=True)
        tr = client.step([(int(v), 0.0) for v in obs.vehicles])

Every read waits at most `timeout_s` (poll on the pipe), so a stuck or dead server is an exception, never a
hang: `HarnessError` carries the server's own `Error` message (the client stays usable), and
`HarnessConnectionError` names the exit status and the tail of the server's stderr when the process dies, the
stream breaks or a read times out (the client is then closed).

Per-step cost (this is the training hot loop): frames are written with one `os.write` and node features and
edges are decoded with one `numpy.frombuffer` each, zero-copy into the frame (the arrays are read-only).
`python -m model_export.serve_client HARNESS` measures whole episodes, an action for every vehicle, shield on,
seeds 1-3, resets not timed. On the shared 2-core VM while other jobs ran (load 4-6; best run, then the range):

| binary | paper (300 s episodes) | reference (100 s, ends at ~30 s) |
|---|---:|---:|
| `target/release/sim-harness` | 6 000 steps/s (1 100-6 000) | 6 000 steps/s (1 300-6 000) |
| `target/debug/sim-harness` | 2 200 steps/s (900-2 200) | 2 600 steps/s (1 200-2 800) |

The client itself costs 50-70 µs of CPU per step (decoding and `CompactGraph.validate` included; the
`IntersectionEnv` layer adds 20-40 µs); the rest is the round trip through the harness and SUMO. For comparison,
`sim-harness run` (the same loop with the native model inferring, no pipe) gave 4 564 steps/s on the paper scenario in
the same session.
"""

from __future__ import annotations

import argparse
import os
import select
import shutil
import struct
import subprocess
import tempfile
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Final, Literal, NoReturn, TypeVar

import numpy as np

from model_export import contract
from model_export.graphs import EDGE_DTYPE, CompactGraph

PROTOCOL_VERSION: Final[int] = 1
"""The `serve --stdio` protocol version this client speaks (`sim_harness::serve::VERSION`)."""
MAX_FRAME_LEN: Final[int] = 1 << 20
"""Longest frame either side may send, bytes (`sim_harness::serve::MAX_FRAME_LEN`)."""
DEFAULT_TIMEOUT_S: Final[float] = 120.0
"""Longest wait for one response; a `Reset` of the paper scenario (netconvert, SUMO start) takes seconds."""
SCENARIOS: Final[dict[str, int]] = {"paper": 0, "reference": 1}
ScenarioName = Literal["paper", "reference"]
"""A scenario `reset` accepts (the keys of `SCENARIOS`)."""
"""Scenario name → `Reset.scenario` variant index."""
SUMO_COUPLINGS: Final[tuple[str, ...]] = ("traci", "libsumo")
"""The server's `--sumo` values: SUMO as its child over TraCI, or inside it through libsumo."""
CLOSE_TIMEOUT_S: Final[float] = 10.0
"""Longest wait for the server to exit after `Close` (it only closes SUMO) before it is killed."""
STDERR_TAIL_BYTES: Final[int] = 4000
"""How much of the server's stderr an error message quotes."""

# Request variant indices.
_HELLO, _RESET, _STEP, _CLOSE = 0, 1, 2, 3
# Response variant indices.
_READY, _OBSERVATION, _TRANSITION, _ERROR = 0, 1, 2, 3

_NODE_BYTES: Final[int] = 4 * contract.NODE_FEATURES
_F32_MAX: Final[float] = float(np.finfo(np.float32).max)
_RESET_TAIL = struct.Struct("<fd?")  # omega, duration_s, shield (after the two varints)
_STEP_TAIL = struct.Struct("<3d??")  # reward, terminated, truncated (after the observation)
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
# Precomputed single-byte varints: vehicle numbers below 128 and small counts are the common case.
_SMALL_VARINTS: Final[tuple[bytes, ...]] = tuple(bytes((i,)) for i in range(128))

_T = TypeVar("_T")


class ServeError(RuntimeError):
    """Base of the errors of this module."""


class HarnessError(ServeError):
    """The server answered `Error`: a request it could not serve (it keeps serving)."""

    def __init__(self, message: str) -> None:
        super().__init__(f"sim-harness serve: {message}")
        self.message = message
        """The server's own message."""


class HarnessConnectionError(ServeError):
    """The server exited, the stream broke, a read timed out or a response did not decode; the client is closed."""

    def __init__(self, what: str, returncode: int | None, stderr_tail: str) -> None:
        status = "still running (killed)" if returncode is None else f"exit status {returncode}"
        super().__init__(f"sim-harness serve: {what}; server {status}; its stderr ends with:\n{stderr_tail}")
        self.returncode = returncode
        self.stderr_tail = stderr_tail


@dataclass(frozen=True)
class Ready:
    """The server's answer to `Hello`."""

    version: int
    n_max: int
    relations: int
    node_features: int
    edge_features: int
    a_min: float
    a_max: float
    dt_s: float


@dataclass(frozen=True)
class Observation:
    """The RSU's graph of one step: `vehicles[i]` is the vehicle number in node slot `i`."""

    time_s: float
    vehicles: np.ndarray
    """uint32 `[n]`."""
    graph: CompactGraph


@dataclass(frozen=True)
class Transition:
    """One 0.1 s step: the next observation, `[R_eff, R_env, R_saf]`, the end flags and the step's counters."""

    observation: Observation
    reward: np.ndarray
    """float64 `[3]`."""
    terminated: bool
    truncated: bool
    info: dict[str, int]
    """`collisions`, `arrivals`, `advised`, `local_planning`."""


def _varint(n: int) -> bytes:
    if n < 128:
        return _SMALL_VARINTS[n]
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


class _Decoder:
    """Reads postcard values from one response frame; any overrun or bad value is a ValueError."""

    __slots__ = ("buf", "pos")

    def __init__(self, buf: bytes) -> None:
        self.buf = buf
        self.pos = 0

    def varint(self) -> int:
        buf, pos = self.buf, self.pos
        n = shift = 0
        while True:
            if pos >= len(buf):
                raise ValueError("truncated varint")
            b = buf[pos]
            pos += 1
            n |= (b & 0x7F) << shift
            if b < 0x80:
                self.pos = pos
                return n
            shift += 7
            if shift > 63:
                raise ValueError("varint longer than 64 bits")

    def take(self, n: int) -> int:
        """Advances over `n` bytes and returns where they start."""
        start = self.pos
        if start + n > len(self.buf):
            raise ValueError(f"truncated: {n} bytes wanted at {start}, frame has {len(self.buf)}")
        self.pos = start + n
        return start

    def boolean(self) -> bool:
        b = self.buf[self.take(1)]
        if b > 1:
            raise ValueError(f"bool byte {b:#x}")
        return b == 1

    def string(self) -> str:
        n = self.varint()
        start = self.take(n)
        return self.buf[start : start + n].decode("utf-8", errors="replace")

    def observation(self) -> Observation:
        (time_s,) = _F64.unpack_from(self.buf, self.take(8))
        n = self.varint()
        if n > contract.N_MAX:
            raise ValueError(f"{n} vehicles, more than N_MAX = {contract.N_MAX}")
        vehicles = np.fromiter((self.varint() for _ in range(n)), np.uint32, n)
        n_nodes = self.varint()
        if n_nodes != n:
            raise ValueError(f"{n_nodes} node feature rows for {n} vehicles")
        nodes = np.frombuffer(self.buf, "<f4", contract.NODE_FEATURES * n, self.take(_NODE_BYTES * n))
        m = self.varint()
        edges = np.frombuffer(self.buf, EDGE_DTYPE, m, self.take(EDGE_DTYPE.itemsize * m))
        (omega,) = _F32.unpack_from(self.buf, self.take(4))
        graph = CompactGraph(nodes.reshape(n, contract.NODE_FEATURES), edges, float(omega))
        graph.validate()
        return Observation(float(time_s), vehicles, graph)

    def finish(self) -> None:
        if self.pos != len(self.buf):
            raise ValueError(f"{len(self.buf) - self.pos} trailing bytes")


class ServeClient:
    """One `sim-harness serve --stdio` process, its episodes reused until `close()`.

    `harness` is the sim-harness binary. The server runs with the repository root as its working directory, so
    that it finds SUMO in the project's `.venv` (SUMO_HOME and PATH are honoured too). `work_dir` holds each
    episode's scenario files and `sumo.log` (default: a temporary folder, deleted once the server has exited).
    `sumo` is how the server runs SUMO: `"traci"` (a child process) or `"libsumo"` (inside the server, which
    needs a harness built with `--features libsumo`). `gui=True` runs each episode in sumo-gui (`serve --gui`,
    TraCI only; it needs a display).
    """

    def __init__(
        self,
        harness: str | os.PathLike[str],
        *,
        work_dir: str | os.PathLike[str] | None = None,
        sumo: str = "traci",
        timeout_s: float = DEFAULT_TIMEOUT_S,
        a_min: float = contract.A_MIN,
        a_max: float = contract.A_MAX,
        cwd: str | os.PathLike[str] | None = None,
        gui: bool = False,
    ) -> None:
        harness = Path(harness)
        if not (harness.is_file() and os.access(harness, os.X_OK)):
            raise FileNotFoundError(f"sim-harness binary {harness} does not exist or is not executable "
                                    "(build it with `cargo build --release -p sim-harness`)")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        if sumo not in SUMO_COUPLINGS:
            raise ValueError(f"sumo {sumo!r}: expected one of {list(SUMO_COUPLINGS)}")
        if gui and sumo != "traci":
            raise ValueError(f"gui: sumo-gui runs over TraCI only, not sumo={sumo!r}")
        self.timeout_s = float(timeout_s)
        # `--a-min=-5.0`, one argument: a separate "-5.0" could be taken for a flag.
        args = [str(harness.resolve()), "serve", "--stdio", f"--a-min={float(a_min)!r}", f"--a-max={float(a_max)!r}",
                f"--sumo={sumo}"]
        if gui:
            args.append("--gui")
        # Without a work_dir the client makes the temporary folder itself, not the server: a killed server could
        # not delete its own.
        self._temp_dir = tempfile.mkdtemp(prefix="sim-harness-serve-") if work_dir is None else None
        self.work_dir = Path(work_dir).resolve() if work_dir is not None else Path(self._temp_dir or "")
        """Where the episodes' scenario files and `sumo.log` go."""
        args.append(f"--work-dir={self.work_dir}")
        self.command: tuple[str, ...] = tuple(args)
        """The server's command line."""
        # A file, not a pipe, for stderr: nobody has to drain it, and its tail is there to quote after a crash.
        self._stderr: IO[bytes] = tempfile.TemporaryFile(prefix="sim-harness-serve-stderr-")
        try:
            self._proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr,
                                          cwd=Path(cwd) if cwd is not None else _default_cwd(), bufsize=0)
        except BaseException:
            self._stderr.close()
            if self._temp_dir is not None:
                shutil.rmtree(self._temp_dir, ignore_errors=True)
            raise
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._in_fd = self._proc.stdin.fileno()
        self._out_fd = self._proc.stdout.fileno()
        self._poll = select.poll()
        self._poll.register(self._out_fd, select.POLLIN)
        self._buf = bytearray()
        self._closed = False
        # Kills the server if the client is dropped without close(), so no orphan SUMO is left running.
        self._finalizer = weakref.finalize(self, _kill, self._proc, self._temp_dir)
        try:
            self.ready = self.hello()
        except BaseException:
            self.close()
            raise
        for name, want in (("n_max", contract.N_MAX), ("relations", contract.RELATIONS),
                           ("node_features", contract.NODE_FEATURES), ("edge_features", contract.EDGE_FEATURES),
                           ("a_min", float(np.float32(a_min))), ("a_max", float(np.float32(a_max)))):
            got = getattr(self.ready, name)
            if got != want:
                self.close()
                raise ServeError(f"sim-harness serve: Ready.{name} = {got}, this client expects {want} "
                                 "(model_export.contract)")

    # --- requests -------------------------------------------------------------------------------------------

    def hello(self) -> Ready:
        """Handshake: the server's sizes; a version mismatch is a HarnessError."""
        d = self._request(_SMALL_VARINTS[_HELLO] + _varint(PROTOCOL_VERSION), _READY)

        def parse() -> Ready:
            version, n_max, relations, node_features, edge_features = (d.varint() for _ in range(5))
            a_min, a_max = (_F32.unpack_from(d.buf, d.take(4))[0] for _ in range(2))
            (dt_s,) = _F64.unpack_from(d.buf, d.take(8))
            d.finish()
            return Ready(version, n_max, relations, node_features, edge_features, a_min, a_max, dt_s)

        ready = self._decode(parse)
        if ready.version != PROTOCOL_VERSION:
            self._broken(f"Ready.version = {ready.version}, this client speaks {PROTOCOL_VERSION}")
        return ready

    def reset(self, scenario: ScenarioName, seed: int, omega: float, duration_s: float,
              shield: bool) -> Observation:
        """Starts an episode (ending any running one); `duration_s` 0 keeps the scenario's own duration."""
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario {scenario!r}: expected one of {sorted(SCENARIOS)}")
        if not 0 <= seed < 1 << 64:
            raise ValueError(f"seed {seed} does not fit u64")
        payload = (_SMALL_VARINTS[_RESET] + _SMALL_VARINTS[SCENARIOS[scenario]] + _varint(int(seed))
                   + _RESET_TAIL.pack(_f32(omega, "omega"), float(duration_s), bool(shield)))
        d = self._request(payload, _OBSERVATION)
        obs = self._decode(d.observation)
        self._decode(d.finish)
        return obs

    def step(self, actions: Sequence[tuple[int, float]]) -> Transition:
        """Accelerations (m/s²) keyed by vehicle number of the last observation; missing vehicles plan locally."""
        parts = [_SMALL_VARINTS[_STEP], _varint(len(actions))]
        for vehicle, accel in actions:
            if not 0 <= vehicle < 1 << 32:
                raise ValueError(f"vehicle number {vehicle} does not fit u32")
            parts.append(_varint(int(vehicle)))
            parts.append(_F32.pack(_f32(accel, f"acceleration of vehicle {vehicle}")))
        d = self._request(b"".join(parts), _TRANSITION)
        return self._decode(lambda: self._transition(d))

    def close(self) -> None:
        """Sends `Close`, waits for the server to exit (killed after `CLOSE_TIMEOUT_S`); idempotent."""
        if self._closed:
            return
        self._closed = True
        proc = self._proc
        if proc.poll() is None:
            try:
                self._write(_SMALL_VARINTS[_CLOSE])
            except ServeError:
                pass  # already gone: reaped below
        try:
            proc.wait(min(self.timeout_s, CLOSE_TIMEOUT_S))
        except subprocess.TimeoutExpired:
            _kill(proc)
        self._release()

    @property
    def pid(self) -> int:
        """The server's process id."""
        return self._proc.pid

    @property
    def returncode(self) -> int | None:
        """The server's exit status, None while it runs."""
        return self._proc.poll()

    def __enter__(self) -> ServeClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # --- framing ----------------------------------------------------------------------------------------------

    def _request(self, payload: bytes, expect: int) -> _Decoder:
        """Sends one request and returns a decoder positioned after the expected response variant."""
        if self._closed:
            raise ServeError("sim-harness serve: the client is closed (by close() or after the server failed); "
                             "start a new one")
        try:
            self._write(payload)
            frame = self._read_frame()
        except ServeError:
            raise
        except BaseException:
            # Interrupted mid-request (e.g. Ctrl-C): the late answer would be taken for the next request's.
            self._closed = True
            _kill(self._proc)
            self._release()
            raise
        d = _Decoder(frame)
        variant = self._decode(d.varint)
        if variant == expect:
            return d
        if variant == _ERROR:
            message = self._decode(d.string)
            raise HarnessError(message)
        self._broken(f"response variant {variant}, expected {expect}")

    def _write(self, payload: bytes) -> None:
        frame = memoryview(len(payload).to_bytes(4, "little") + payload)
        try:
            while frame:
                frame = frame[os.write(self._in_fd, frame) :]
        except OSError as e:  # BrokenPipeError when the server is gone
            self._broken(f"writing a request failed ({e})")

    def _read_frame(self) -> bytes:
        buf = self._buf
        deadline = time.monotonic() + self.timeout_s
        while len(buf) < 4:
            self._fill(deadline)
        n = int.from_bytes(buf[:4], "little")
        if n > MAX_FRAME_LEN:
            self._broken(f"response frame length {n} exceeds {MAX_FRAME_LEN}")
        while len(buf) < 4 + n:
            self._fill(deadline)
        frame = bytes(buf[4 : 4 + n])
        del buf[: 4 + n]
        return frame

    def _fill(self, deadline: float) -> None:
        """Appends what the pipe has to the buffer, waiting until `deadline` at most."""
        while True:
            left_ms = max(0, int((deadline - time.monotonic()) * 1000))
            if self._poll.poll(left_ms):  # PEP 475: a signal does not cut the wait short
                break
            if left_ms == 0:
                self._broken(f"no response within {self.timeout_s} s")
        chunk = os.read(self._out_fd, 1 << 16)
        if not chunk:
            self._broken("the server closed its output (it exited or crashed)")
        self._buf += chunk

    def _decode(self, what: Callable[[], _T]) -> _T:
        """Runs one decoding step; a response that does not decode means client and server disagree."""
        try:
            return what()
        except ValueError as e:
            self._broken(f"a response did not decode ({e})")

    def _transition(self, d: _Decoder) -> Transition:
        observation = d.observation()
        start = d.take(_STEP_TAIL.size)
        r_eff, r_env, r_saf, terminated, truncated = _STEP_TAIL.unpack_from(d.buf, start)
        if d.buf[start + 24] > 1 or d.buf[start + 25] > 1:
            raise ValueError("bool byte out of range in terminated/truncated")
        info = {"collisions": d.varint(), "arrivals": d.varint(), "advised": d.varint(),
                "local_planning": d.varint()}
        d.finish()
        return Transition(observation, np.array((r_eff, r_env, r_saf), np.float64), terminated, truncated, info)

    def _broken(self, what: str) -> NoReturn:
        """Closes the session (killing the server if it still runs) and raises with its status and stderr tail."""
        proc = self._proc
        try:
            returncode: int | None = proc.wait(1.0)
        except subprocess.TimeoutExpired:
            returncode = None
        self._closed = True
        if returncode is None:
            _kill(proc)
        tail = _tail(self._stderr)
        self._release()
        raise HarnessConnectionError(what, returncode, tail)

    def _release(self) -> None:
        """Closes the pipes and the stderr file of an exited server."""
        for stream in (self._proc.stdin, self._proc.stdout):
            if stream is not None:
                stream.close()  # unbuffered (bufsize=0): nothing to flush into a broken pipe
        self._stderr.close()
        self._finalizer()  # the process has exited: this only removes the temporary folder


def _f32(x: float, what: str) -> float:
    """`x` as a Python float that packs as f32; non-finite values pass (the server plans locally for them)."""
    x = float(x)
    if abs(x) > _F32_MAX and np.isfinite(x):
        raise ValueError(f"{what} = {x} does not fit f32")
    return x


def _tail(f: IO[bytes]) -> str:
    try:
        f.flush()
        size = f.seek(0, os.SEEK_END)
        f.seek(max(0, size - STDERR_TAIL_BYTES))
        text = f.read().decode("utf-8", errors="replace").rstrip()
    except (OSError, ValueError) as e:
        return f"(stderr unreadable: {e})"
    return text or "(nothing)"


def _kill(proc: subprocess.Popen[bytes], temp_dir: str | None = None) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()
    if temp_dir is not None:
        shutil.rmtree(temp_dir, ignore_errors=True)


def repo_root() -> Path:
    """The repository root: model-export/model_export/serve_client.py → three levels up."""
    return Path(__file__).resolve().parents[2]


def _default_cwd() -> Path | None:
    """The repository root when this is a checkout (its `.venv` holds SUMO), else the caller's directory."""
    root = repo_root()
    return root if (root / "Cargo.toml").is_file() else None


def bench(harness: str | os.PathLike[str], scenario: ScenarioName, duration_s: float,
          episodes: int, shield: bool = True) -> float:
    """Steps per second over whole episodes, an action (0.5 m/s²) for every vehicle; resets not timed."""
    steps, seconds = 0, 0.0
    with ServeClient(harness) as client:
        for seed in range(1, episodes + 1):
            obs = client.reset(scenario, seed, 0.5, duration_s, shield)
            start = time.perf_counter()
            while True:
                tr = client.step([(v, 0.5) for v in obs.vehicles.tolist()])
                obs, steps = tr.observation, steps + 1
                if tr.terminated or tr.truncated:
                    break
            seconds += time.perf_counter() - start
    return steps / seconds


def main() -> None:
    """`python -m model_export.serve_client HARNESS`: the steps/s figures of the module docstring."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("harness", help="the sim-harness binary")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--paper-duration", type=float, default=300.0, help="s of each paper episode")
    args = parser.parse_args()
    cases: tuple[tuple[ScenarioName, float], ...] = (("paper", args.paper_duration), ("reference", 0.0))
    for scenario, duration_s in cases:
        rate = bench(args.harness, scenario, duration_s, args.episodes)
        print(f"{scenario}: {rate:.0f} steps/s")


if __name__ == "__main__":
    main()
