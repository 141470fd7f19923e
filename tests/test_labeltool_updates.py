"""What one action sends to the browser (issue 14, responsiveness), read off the wire by a headless
viser client: the panel's acknowledgement travels first in a batch of GUI messages only (the
browser applies those at once; a batch with any scene message waits for its next 3D frame), the
scene follows in one batch, an accept sends no point cloud or image, and a frame switch sends the
point cloud and the image once each."""
from __future__ import annotations

import time

from labeltool_fixtures import app_and_client
from wsclient import Batch, HeadlessClient


def _quiet(client: HeadlessClient, after: float, quiet_s: float = 0.6, timeout: float = 20.0) -> list[Batch]:
    """The batches received after `after`, once none has come for quiet_s."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        n = len(client.batches)
        time.sleep(quiet_s)
        if len(client.batches) == n:
            break
    return [b for b in client.batches if b.t >= after]


def _is_gui(msg: dict) -> bool:
    return msg.get("type", "").startswith(("Gui", "Notification"))


def _scene_batches(batches: list[Batch]) -> list[Batch]:
    return [b for b in batches if any(not _is_gui(m) for m in b.messages)]


def _updates_of(batches: list[Batch], name: str, prop: str) -> int:
    return sum(1 for b in batches for m in b.messages
               if m.get("name") == name and prop in m.get("updates", {}))


def _check_ack_first(batches: list[Batch], status: str) -> Batch:
    """The batch with the status text holds GUI messages only and comes before every scene
    message; the scene's messages come in one batch, which is returned."""
    ack = next(b for b in batches if status.encode() in b.payload)
    assert all(_is_gui(m) for m in ack.messages), [m.get("type") for m in ack.messages]
    scene = _scene_batches(batches)
    assert len(scene) == 1, [[m.get("type") for m in b.messages] for b in scene]
    assert ack.t <= scene[0].t and batches.index(ack) < batches.index(scene[0])
    return scene[0]


def test_an_action_sends_its_acknowledgement_first_and_the_scene_in_one_batch(tmp_path):
    with app_and_client(tmp_path, boxes_per_frame=3) as (_app, client):
        _quiet(client, 0.0)                      # the first frame's background updates are out
        t0 = client.trigger("Accept box")
        client.wait_for_text("saved actions: 1", after=t0, timeout=10)
        accept = _quiet(client, t0)
        scene = _check_ack_first(accept, "saved actions: 1")
        assert _updates_of(accept, "/lidar", "points") == 0 and _updates_of(accept, "/bev", "_data") == 0
        assert _updates_of([scene], "/boxes", "colors") == 1        # the accepted box changed colour
        assert sum(b.nbytes for b in accept) < 8 * 1024 and sum(len(b.messages) for b in accept) <= 16

        t1 = client.trigger("Next frame")
        client.wait_for_text("t = 100.50 s", after=t1, timeout=10)
        switch = _quiet(client, t1)
        scene = _check_ack_first(switch, "t = 100.50 s")
        assert _updates_of([scene], "/lidar", "points") == 1 and _updates_of(switch, "/lidar", "points") == 1
        assert _updates_of([scene], "/bev", "_data") == 1 and _updates_of(switch, "/bev", "_data") == 1
