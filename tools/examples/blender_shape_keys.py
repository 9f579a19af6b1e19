"""Drive a Blender mesh's shape keys from streamer's VMC output (ARKit names with ``--vmc-map arkit52``).

In Blender: select the face mesh (its shape keys named like the blend shapes, e.g. ARKit's ``jawOpen``), open this
file in the Text Editor and press Run Script. It listens on UDP (default 127.0.0.1:39539, VMC's port), and a timer
applies each frame's ``/VMC/Ext/Blend/Val`` values at its ``/VMC/Ext/Blend/Apply`` (values wait for Apply, as VMC
receivers do, so a frame split over several bundles is never shown half applied). Shape keys the stream does not
name are left alone; names the mesh lacks are ignored. Run it again to stop the previous listener.

Blender's Python has no OSC package, so the few OSC types VMC uses (``s``, ``f``, ``i``, bundles) are read here
directly. Outside Blender (for a test, or to watch a stream) run
``python tools/examples/blender_shape_keys.py [--port 39539] [--count N]``: it prints the values it would set.
"""

from __future__ import annotations

import json
import socket
import struct
import sys

PORT = 39539


def _string(data: bytes, pos: int) -> tuple[str, int]:
    end = data.index(b"\x00", pos)
    return data[pos:end].decode("utf-8"), (end + 4) & ~3


def osc_messages(data: bytes):
    """(address, args) of every message of a datagram (bundles unpacked), reading s, f, i and d."""
    if data.startswith(b"#bundle\x00"):
        pos = 16
        while pos + 4 <= len(data):
            (size,) = struct.unpack_from(">i", data, pos)
            yield from osc_messages(data[pos + 4:pos + 4 + size])
            pos += 4 + size
        return
    address, pos = _string(data, 0)
    if pos >= len(data):
        yield address, []
        return
    tags, pos = _string(data, pos)
    args = []
    for tag in tags[1:]:
        if tag == "s":
            text, pos = _string(data, pos)
            args.append(text)
        elif tag in "fi":
            args.append(struct.unpack_from(">f" if tag == "f" else ">i", data, pos)[0])
            pos += 4
        elif tag == "d":
            args.append(struct.unpack_from(">d", data, pos)[0])
            pos += 8
        else:
            return  # a type VMC does not use: skip the message
    yield address, args


class ShapeKeyDriver:
    """Collects ``/VMC/Ext/Blend/Val`` and writes them to ``key_blocks`` (name -> object with ``.value``) at
    ``/VMC/Ext/Blend/Apply``."""

    def __init__(self, key_blocks):
        self.key_blocks = key_blocks
        self.waiting: dict[str, float] = {}
        self.frames = 0

    def feed(self, datagram: bytes) -> dict | None:
        """Read one datagram; returns the values applied when it held an Apply, else None."""
        applied = None
        try:
            messages = list(osc_messages(datagram))
        except (ValueError, struct.error, UnicodeDecodeError):
            return None  # not OSC: ignore it, keep listening
        for address, args in messages:
            if address == "/VMC/Ext/Blend/Val" and len(args) == 2 and isinstance(args[0], str):
                self.waiting[args[0]] = float(args[1])
            elif address == "/VMC/Ext/Blend/Apply":
                applied, self.waiting = self.waiting, {}
                for name, value in applied.items():
                    block = self.key_blocks.get(name)
                    if block is None and name[:1].isupper():
                        # The VMC output's default with the shipped map spells names as a VRM avatar's
                        # expressions (JawOpen); a mesh's shape keys keep Apple's spelling (jawOpen).
                        block = self.key_blocks.get(name[:1].lower() + name[1:])
                    if block is not None:
                        block.value = value
                self.frames += 1
        return applied


def listen(port: int = PORT, host: str = "127.0.0.1") -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((host, port))
    sock.setblocking(False)
    return sock


def drain(sock: socket.socket, driver: ShapeKeyDriver) -> list:
    """Every datagram waiting on ``sock`` fed to ``driver``; the frames applied."""
    applied = []
    while True:
        try:
            datagram = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return applied
        frame = driver.feed(datagram)
        if frame is not None:
            applied.append(frame)


def run_in_blender(port: int = PORT) -> None:
    import bpy  # only inside Blender

    previous = bpy.app.driver_namespace.pop("streamer_shape_keys", None)
    if previous is not None:
        if bpy.app.timers.is_registered(previous["timer"]):
            bpy.app.timers.unregister(previous["timer"])
        previous["socket"].close()
    mesh = bpy.context.object
    driver = ShapeKeyDriver(mesh.data.shape_keys.key_blocks)
    sock = listen(port)

    def tick():
        drain(sock, driver)
        return 1.0 / 120.0  # poll at 120 Hz; Blender redraws what changed

    bpy.app.timers.register(tick)
    bpy.app.driver_namespace["streamer_shape_keys"] = {"timer": tick, "socket": sock}
    print(f"streamer: driving {mesh.name}'s shape keys from UDP {port}")


class _PrintedKey:
    def __init__(self):
        self.value = 0.0


def main(argv) -> int:
    import argparse

    parser = argparse.ArgumentParser(description="print the shape key values a VMC stream sets")
    parser.add_argument("--port", type=int, default=PORT)
    parser.add_argument("--count", type=int, default=None, help="stop after this many frames")
    parser.add_argument("--keys", default="", help="comma-separated shape key names to print (default: all sent)")
    args = parser.parse_args(argv)
    sock = listen(args.port)
    sock.setblocking(True)
    keys = {name: _PrintedKey() for name in args.keys.split(",") if name}
    driver = ShapeKeyDriver(keys if keys else _AnyKey())
    print(json.dumps({"listening": sock.getsockname()[1]}), flush=True)
    try:
        while args.count is None or driver.frames < args.count:
            frame = driver.feed(sock.recv(65536))
            if frame is not None:
                shown = {k: round(v.value, 6) for k, v in driver.key_blocks.items()}
                print(json.dumps({"frame": driver.frames, "shape_keys": shown}), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        sock.close()
    return 0


class _AnyKey(dict):
    """Outside Blender without --keys: a shape key for every name the stream sends."""

    def get(self, name, default=None):
        return self.setdefault(name, _PrintedKey())


if __name__ == "__main__":
    try:
        import bpy  # noqa: F401
    except ImportError:
        sys.exit(main(sys.argv[1:]))
    run_in_blender()
