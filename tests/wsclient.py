"""A headless viser client over a plain websocket: for the benchmark and load tests, where a
browser would cost seconds per page.

It speaks viser's wire protocol: subprotocol `viser-v<version>`; the server sends batches of
[8 bytes msgpack length][8 bytes compressed length][zstd msgpack][padding][binary buffers];
the client sends one msgpack message per websocket frame. It sends the first camera message (a
client counts as connected after it), learns the uuids of commands and buttons from the
messages that create them, and can trigger them like a keystroke or a click. Every received
batch is kept with its arrival time so a caller can wait for a marker text to arrive.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import msgspec
import viser
import zstandard
from viser import _messages
from websockets.sync.client import connect


@dataclass
class Batch:
    t: float                 # time.perf_counter() at arrival
    payload: bytes           # the decompressed msgpack (markdown text, labels ... are in it)
    messages: list[dict]
    nbytes: int              # size on the wire


@dataclass
class HeadlessClient:
    url: str
    batches: list[Batch] = field(default_factory=list)
    commands: dict[str, str] = field(default_factory=dict)   # label -> uuid
    buttons: dict[str, str] = field(default_factory=dict)    # label -> uuid

    def __post_init__(self) -> None:
        self._cond = threading.Condition()
        self._ws = connect(self.url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"],
                           max_size=None, open_timeout=10)
        self._zstd = zstandard.ZstdDecompressor()
        self._stop = False
        self._thread = threading.Thread(target=self._reader, daemon=True)
        self._thread.start()
        self.send_camera()

    # ------------------------------------------------------------------ sending
    def _send(self, message: Any) -> None:
        self._ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def send_camera(self, width: int = 1280, height: int = 800) -> None:
        self._send(_messages.ViewerCameraMessage(
            wxyz=(1.0, 0.0, 0.0, 0.0), position=(20.0, 0.0, 70.0), fov=0.7, near=1.0, far=1000.0,
            image_height=height, image_width=width, look_at=(20.0, 0.0, 0.0), up_direction=(1.0, 0.0, 0.0)))

    def trigger(self, label: str) -> float:
        """Fire the command (hotkey) with this label; returns the send time (perf_counter)."""
        uuid = self.wait_until(lambda: self.commands.get(label), timeout=10.0)
        t = time.perf_counter()
        self._send(_messages.CommandTriggerMessage(uuid=uuid))
        return t

    def click(self, label: str) -> float:
        """Click the button with this label; returns the send time."""
        uuid = self.wait_until(lambda: self.buttons.get(label), timeout=10.0)
        t = time.perf_counter()
        self._send(_messages.GuiUpdateMessage(uuid=uuid, updates={"value": True}))
        return t

    # ------------------------------------------------------------------ receiving
    def _reader(self) -> None:
        while not self._stop:
            try:
                raw = self._ws.recv()
            except Exception:  # noqa: BLE001 - closed
                return
            t = time.perf_counter()
            if not isinstance(raw, (bytes, bytearray)):
                continue
            n_inner = int.from_bytes(raw[0:8], "little")
            n_comp = int.from_bytes(raw[8:16], "little")
            payload = self._zstd.decompress(raw[16:16 + n_comp], max_output_size=n_inner)
            try:
                msgs = msgspec.msgpack.decode(payload).get("messages", [])
            except Exception:  # noqa: BLE001 - keep the raw batch for marker searches anyway
                msgs = []
            with self._cond:
                for msg in msgs:
                    kind = msg.get("type", "")
                    if kind == "RegisterCommandMessage":
                        self.commands[msg["props"]["label"]] = msg["uuid"]
                    elif kind == "GuiButtonMessage":
                        self.buttons[msg["props"]["label"]] = msg["uuid"]
                self.batches.append(Batch(t, payload, msgs, len(raw)))
                self._cond.notify_all()

    def wait_until(self, fn: Callable[[], Any], timeout: float = 10.0) -> Any:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                v = fn()
                if v:
                    return v
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"headless viser client: condition not met within {timeout} s")
                self._cond.wait(left)

    def wait_for_text(self, text: str, after: float, timeout: float = 10.0) -> Batch:
        """The first batch received after `after` (perf_counter) whose payload holds `text`."""
        needle = text.encode()

        def find() -> Batch | None:
            return next((b for b in self.batches if b.t >= after and needle in b.payload), None)

        return self.wait_until(find, timeout)

    def bytes_between(self, t0: float, t1: float) -> int:
        return sum(b.nbytes for b in self.batches if t0 <= b.t <= t1)

    def close(self) -> None:
        self._stop = True
        try:
            self._ws.close()
        except Exception:  # noqa: BLE001
            pass
