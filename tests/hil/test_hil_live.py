"""The live view: a Foxglove WebSocket client on loopback receives the pose and the scene while a simulated
campaign runs, and the campaign's log holds SceneUpdates that Foxglove's official schemas accept."""

from __future__ import annotations

import asyncio
import json
import re
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import matplotlib.image as plt_image
import websockets

from hil.cli import main
from hil.log import format as fmt
from tests.helpers import REPO_ROOT
from tests.hil.test_hil_scene import validate_foxglove

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk's server speaks (the successor of foxglove.websocket.v1)
WANTED = (fmt.TOPIC_POSE, fmt.TOPIC_SCENE)
STATUS = "(status)"  # the key of the server's status messages in what `watch` returns


async def watch(url: str, seconds: float, wanted: tuple[str, ...] | None = WANTED,
                enough: int | None = None) -> dict[str, list[dict[str, Any]]]:
    """Subscribe to the `wanted` topics (None: every one) and collect their messages (decoded JSON) for `seconds`,
    or until each wanted topic has `enough` of them."""
    received: dict[str, list[dict[str, Any]]] = {t: [] for t in wanted or ()}
    subscriptions: dict[int, str] = {}
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL]) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == SUBPROTOCOL
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while (left := end - loop.time()) > 0:
            try:
                message = await asyncio.wait_for(ws.recv(), left)
            except (TimeoutError, websockets.ConnectionClosed):  # time is up, or the campaign ended
                break
            if isinstance(message, str):
                op = json.loads(message)
                if op["op"] == "status":  # the server's word on a subscription that failed, say
                    received.setdefault(STATUS, []).append(op)
                if op["op"] == "advertise":
                    chosen = [c for c in op["channels"] if wanted is None or c["topic"] in wanted]
                    new = [{"id": len(subscriptions) + k, "channelId": c["id"]} for k, c in enumerate(chosen)]
                    subscriptions.update({s["id"]: c["topic"] for s, c in zip(new, chosen, strict=True)})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif message[0] == 0x01:  # message data: opcode, subscription id (u32), log time (u64), payload
                subscription = struct.unpack_from("<I", message, 1)[0]
                received.setdefault(subscriptions[subscription], []).append(json.loads(message[13:]))
                if enough is not None and wanted and all(len(received[t]) >= enough for t in wanted):
                    break
    return received


def test_a_viewer_receives_the_pose_and_the_scene_while_the_campaign_runs(tmp_path: Path) -> None:
    poses = tmp_path / "poses.csv"
    poses.write_text("x,y,z,roll,pitch,yaw\n" + "".join(f"{x},{y},1800,{r},0,0\n" for x, y, r in
                                                        ((0, 0, 0), (120, -60, 4), (-140, 90, -5), (60, 150, 3),
                                                         (-80, -120, 2), (0, 0, 0))))
    log = tmp_path / "run.mcap"
    process = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "--sim", "--poses", str(poses), "-o",
                                str(log), "--live", "0", "--realtime", "0", "--no-progress"], cwd=REPO_ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert process.stderr is not None
        lines = [process.stderr.readline() for _ in range(1)]
        while not (found := re.search(r"live view: (ws://127\.0\.0\.1:\d+)", lines[-1])) and len(lines) < 20 \
                and lines[-1]:
            lines.append(process.stderr.readline())
        assert found, "".join(lines)
        # the scene starts once the campaign has registered the CMM, seconds after the pose: wait for both
        received = asyncio.run(watch(found.group(1), 120.0, enough=20))
        _, err = process.communicate(timeout=180)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, err
    assert len(received[fmt.TOPIC_POSE]) >= 20 and len(received[fmt.TOPIC_SCENE]) >= 20, \
        ({k: len(v) for k, v in received.items()}, received.get(STATUS))
    for topic, schema in ((fmt.TOPIC_POSE, "foxglove.PoseInFrame"), (fmt.TOPIC_SCENE, "foxglove.SceneUpdate")):
        validate_foxglove(schema, received[topic][-1])
    contents = fmt.read_log(log)
    scenes = contents.topic(fmt.TOPIC_SCENE)
    assert scenes and all(len(next(e for e in m.payload["entities"] if e["id"] == "legs")["lines"][0]["points"])
                          == 12 for m in scenes if any(e["id"] == "legs" for e in m.payload["entities"]))
    checked = 0
    for topic, messages in contents.messages.items():
        schema = fmt.TOPIC_SCHEMAS.get(topic, "")
        if schema.startswith("foxglove."):
            for message in messages:
                validate_foxglove(schema, message.payload)
                checked += 1
    assert checked > 100
    picture = tmp_path / "rig.png"
    assert main(["export", str(log), "--scene", str(picture), "--at", "2.5"]) == 0
    image = plt_image.imread(picture)
    assert image.shape[0] > 400 and float(image[..., :3].std()) > 0.05
