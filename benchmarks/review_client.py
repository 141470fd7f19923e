"""One scripted reviewer of bench_labeltool_clients: a headless viser client (tests/wsclient.py)
that sends one label-tool action at a time and waits for its acknowledgement.

Apart from the benchmark so that the client processes, which multiprocessing spawns and which
import only this module, load no label tool, DB or simulator code: the clients share nothing
with the server but the websocket.
"""
from __future__ import annotations

import re
import time
import traceback
from collections import Counter

from viser import _messages

from benchmarks.common import tests_module

ACK_TIMEOUT_S = 60.0
SCRIPT = ("select", "accept", "select", "edit", "accept_all", "verify")
COMMANDS = {"select": "Select next box", "accept": "Accept box", "accept_all": "Accept all",
            "verify": "Mark verified", "next_unverified": "Next unverified frame"}
SAVED_RE = re.compile(r"saved actions: (\d+)")
FRAME_RE = re.compile(r"frame (\d+) \u00b7 t = ")


class Reviewer:
    """A scripted reviewer on a HeadlessClient: sends one action, waits for its acknowledgement."""

    def __init__(self, url: str, name: str) -> None:
        HeadlessClient = tests_module("wsclient").HeadlessClient

        self.name = name
        self.c = HeadlessClient(url)
        self.fields: dict[str, str] = {}      # label of a text / number field -> uuid
        self.values: dict[str, object] = {}   # uuid -> last value seen or sent
        self.status_uuid: str | None = None
        self.status = ""
        self.events: list[tuple[float, str]] = []   # (arrival, status text), not yet consumed
        self.saved = 0
        self.pos = 0                 # position in SCRIPT
        self.need_frame = False      # the open frame is not ours (read-only) or was refused
        self.acks: Counter = Counter()        # acknowledged writes per kind (all phases and setup)
        self.verified_frames: list[int] = []
        self.lease_races = 0
        self.refused = 0
        self.frame: int | None = None
        t, text = self._wait_status(0.0)
        self._absorb(text)
        # our own name: the "Name" field, then "Use this name" (the session reopens its frame)
        self._set_field("Name", name)
        t0 = self.c.click("Use this name")
        _t, text = self._wait_status(t0, lambda s: f"annotator **{name}**" in s)
        self._absorb(text)
        while "**Read-only:**" in self.status:   # another client holds this frame: find our own
            self.lease_races += 1
            self._act("next_unverified")

    # ------------------------------------------------------------------ wire
    def _scan(self) -> None:
        """Fold the batches received since the last call into fields / values / status events
        (called with the client's condition held, from wait_until)."""
        for b in self.c.batches:
            for m in b.messages:
                kind = m.get("type")
                if kind in ("GuiTextMessage", "GuiNumberMessage"):
                    self.fields[m["props"]["label"]] = m["uuid"]
                    self.values[m["uuid"]] = m.get("value")
                elif kind == "GuiUpdateMessage":
                    up = m.get("updates", {})
                    if "value" in up and m["uuid"] in self.values:
                        self.values[m["uuid"]] = up["value"]
                    text = up.get("_markdown")
                    if isinstance(text, str):
                        if self.status_uuid is None and "saved actions:" in text:
                            self.status_uuid = m["uuid"]
                        if m["uuid"] == self.status_uuid:
                            self.events.append((b.t, text))
        # consumed: the reader thread appends under the same condition, and this client never
        # searches old batches (HeadlessClient.wait_for_text would)
        self.c.batches.clear()

    def _wait_status(self, after: float, pred=None, timeout: float = ACK_TIMEOUT_S) -> tuple[float, str]:
        """The first status update that arrived after `after` (and satisfies pred)."""
        def find():
            self._scan()
            while self.events:
                t, text = self.events.pop(0)
                if t >= after and (pred is None or pred(text)):
                    return t, text
            return None

        return self.c.wait_until(find, timeout=timeout)

    def _set_field(self, label: str, value: object) -> float:
        uuid = self.c.wait_until(lambda: (self._scan(), self.fields.get(label))[1], timeout=10.0)
        self.values[uuid] = value
        t = time.perf_counter()
        self.c._send(_messages.GuiUpdateMessage(uuid=uuid, updates={"value": value}))
        return t

    def _absorb(self, text: str) -> None:
        self.status = text
        m = SAVED_RE.search(text)
        if m:
            self.saved = int(m.group(1))
        f = FRAME_RE.search(text)
        if f:
            self.frame = int(f.group(1))

    # ------------------------------------------------------------------ actions
    def _act(self, kind: str) -> tuple[float, bool]:
        """Send one action and wait for its acknowledgement; returns (seconds, wrote)."""
        before, frame_before = self.saved, self.frame
        if kind == "edit":
            uuid = self.fields["Length (m)"]
            cur = float(self.values.get(uuid) or 4.5)
            t0 = self._set_field("Length (m)", round(cur + 0.25 if cur < 5.5 else cur - 0.25, 2))
        else:
            t0 = self.c.trigger(COMMANDS[kind])
        t1, text = self._wait_status(t0)
        self._absorb(text)
        wrote = self.saved == before + 1
        if wrote:
            self.acks[kind] += 1
            if kind == "verify":
                self.verified_frames.append(frame_before)
        refused = "**Refused:**" in text or (kind in ("accept", "edit", "verify") and not wrote)
        if kind in ("verify", "next_unverified"):
            if "no unverified frame left" in text or "only unverified frame left" in text:
                raise RuntimeError(f"{self.name}: the project ran out of unverified frames; make it bigger")
            self.pos = 0
            self.need_frame = "**Read-only:**" in text
            self.lease_races += self.need_frame
        elif refused:
            self.refused += 1
            self.need_frame = True
        else:
            self.pos += 1
        return t1 - t0, wrote

    def run(self, seconds: float) -> dict:
        """Review for `seconds`; per action (kind, ms, wrote)."""
        out = []
        races0, refused0 = self.lease_races, self.refused
        t_start = time.perf_counter()
        deadline = t_start + seconds
        while time.perf_counter() < deadline:
            kind = "next_unverified" if self.need_frame else SCRIPT[self.pos % len(SCRIPT)]
            dt, wrote = self._act(kind)
            out.append((kind, 1e3 * dt, wrote))
        return {"name": self.name, "actions": out, "seconds": time.perf_counter() - t_start,
                "lease_races": self.lease_races - races0, "refused": self.refused - refused0}

    def totals(self) -> dict:
        return {"name": self.name, "acks": dict(self.acks), "verified_frames": self.verified_frames,
                "saved": self.saved}

    def close(self) -> None:
        self.c.close()


def client_main(conn, url: str, name: str) -> None:
    """A client process: a Reviewer that answers "run", "totals" and "stop" on `conn`."""
    r = None
    try:
        r = Reviewer(url, name)
        conn.send(("ready", None))
        while True:
            msg = conn.recv()
            if msg[0] == "run":
                conn.send(("done", r.run(msg[1])))
            elif msg[0] == "totals":
                conn.send(("totals", r.totals()))
            elif msg[0] == "stop":
                break
    except Exception:  # noqa: BLE001 - reported to the parent, which fails the benchmark with it
        conn.send(("error", traceback.format_exc()))
    finally:
        if r is not None:
            r.close()
