"""A live session on the real JawMoCap calibration, fed literal datagrams with arrival times of the test's choosing:
no sockets, no sleeps. What it sends is decoded back with the receive side's assembler."""

from __future__ import annotations

import numpy as np

from live_helpers import frame_datagram, live_files
from streamer.core.pipeline import Pipeline
from streamer.live.outputs import OscOutput
from streamer.live.session import LiveSession, PerformerSetup
from streamer.sources import Datagram, OutputAssembler

SENDER = ("127.0.0.1", 50000)
OTHER = ("127.0.0.1", 50001)
DESTINATION = ("127.0.0.1", 9)   # never sent to: the session only encodes


class FakeClock:
    """Nanoseconds; the test moves it."""

    def __init__(self, start_s: float = 1000.0):
        self.ns = int(start_s * 1e9)

    def __call__(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> None:
        self.ns += int(seconds * 1e9)


class SessionRig:
    """A session, its clock and what it sent (decoded per frame number)."""

    def __init__(self, *, stats="frozen", outputs=True, rate=1.5, solver=None, **session_args):
        files = live_files()
        self.calibration = files["calibration_obj"]
        self.data = files["excerpt"].reorder(self.calibration.markers).frames
        self.pipeline = Pipeline(self.calibration, rate=rate, stats=stats, solver=solver)
        self.clock = FakeClock()
        setup = PerformerSetup("jaw", self.pipeline, regions={})
        self.output = OscOutput("osc 127.0.0.1:9", DESTINATION, [setup], False) if outputs else None
        self.session = LiveSession([setup], [self.output] if outputs else [], clock=self.clock,
                                   wall_clock=lambda: 0.0, **session_args)
        self.assembler = OutputAssembler()
        self.out: dict[int, tuple[float, np.ndarray]] = {}
        self.muscles: dict[int, np.ndarray] = {}

    def positions(self, n: int) -> np.ndarray:
        return self.data[n % len(self.data)]

    def good(self, n: int, time_s: float | None = None, positions=None) -> bytes:
        return frame_datagram(n, n / 60 if time_s is None else time_s, self.positions(n) if positions is None
                              else positions)

    def feed(self, *datagrams, peer=SENDER, step_s: float = 1 / 240) -> None:
        """One read batch: these datagrams, arriving ``step_s`` apart from now on."""
        batch = []
        for data in datagrams:
            batch.append(Datagram(data, peer, self.clock.ns))
            self.clock.advance(step_s)
        self.collect(self.session.receive_datagrams(batch))

    def feed_each(self, *datagrams, peer=SENDER, step_s: float = 1 / 60) -> None:
        """Each datagram in a read batch of its own, ``step_s`` apart (a paced sender)."""
        for data in datagrams:
            self.feed(data, peer=peer, step_s=step_s)

    def collect(self, sends) -> None:
        for send in sends:
            for kind, number, t, values, _ in self.assembler.feed(send.payload):
                if kind == "markers":
                    assert number not in self.out, f"frame {number} sent twice"
                    self.out[number] = (t, values)
                else:
                    self.muscles[number] = values

    def reference(self, numbers, positions_of=None, times=None, **pipeline_args) -> dict[int, np.ndarray]:
        """What a fresh pipeline makes of these frames in this order (float32, as OSC carries it)."""
        from streamer.core.frames import MarkerFrame

        args = dict(rate=1.5, stats="frozen")
        args.update(pipeline_args)
        pipeline = Pipeline(self.calibration, **args)
        out = {}
        for n in numbers:
            p = self.positions(n) if positions_of is None else positions_of(n)
            t = n / 60 if times is None else times(n)
            out[n] = pipeline.push(MarkerFrame(n, t, p)).exaggerated.astype(np.float32)
        return out

    @property
    def rejected(self) -> dict:
        return dict(self.session.rejected)
