"""Try what an outsider, a robot or the observer should not be able to do to a run.

Run as a process of its own (a real Zenoh client of the world):
    python tests/intruder.py ENDPOINT RUN TARGET [CREDENTIALS USER [PASSWORD]]
with TARGET the robot it attacks, CREDENTIALS a run's credentials file and USER the
identity it logs in as (PASSWORD overrides the file's: a wrong password). Without
CREDENTIALS it brings no credentials at all. It prints one JSON line: whether it
connected (and the error if not), what it published, and how many samples it received
from the run in all and on the target's own keys. Used by tests/test_security.py.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path

from zenform.agents.wire import STATE
from zenform.transport import codec
from zenform.transport.bridge import open_bridge
from zenform.transport.codec import CommandMsg, ControlMsg, PoseMsg, StateMsg
from zenform.transport.errors import TransportError
from zenform.transport.keys import Keys
from zenform.transport.security import read_credentials
from zenform.transport.session import Login, Security, client

SHARED = (6, 0.3, 1.2, 1, 0, 1, False, False, False, 0, (1.5, 0.0, 2), None)
LISTEN = 3.0  # s spent listening and publishing
PERIOD = 0.05  # s between two rounds of forged messages


async def intrude(endpoint: str, run: str, target: int, security: Security) -> dict:
    keys = Keys(run)
    heard: dict[str, int] = {}

    def on_any(key: str, _data: bytes) -> None:
        heard[key] = heard.get(key, 0) + 1

    forged = {
        keys.control: codec.encode_control(ControlMsg("stop", reason="intruder")),
        keys.pose(target): codec.encode_pose(PoseMsg(target, 1, 0.1, 50.0, 50.0)),
        keys.broadcast(target): STATE.encode(
            StateMsg(target, 10**6, 1e3, 50.0, 50.0, 1.0, 1.0, SHARED)
        ),
        keys.command(target): codec.encode_command(CommandMsg(target, 10**6, 1.0, 1.0)),
    }
    try:
        async with open_bridge(client(endpoint, timeout=3, security=security)) as bridge:
            bridge.subscribe(f"{keys.root}/**", on_any, codec.MAX_DELIVERY_BYTES)
            bridge.subscribe(f"{keys.root}/world/{target}/*", on_any, codec.MAX_DELIVERY_BYTES)
            setup = await bridge.query(keys.setup(target), 1.0)
            sent = 0
            deadline = time.monotonic() + LISTEN
            while time.monotonic() < deadline:
                for key, payload in forged.items():
                    bridge.put(key, payload)  # sent to the hub, wanted or not
                    sent += 1
                await asyncio.sleep(PERIOD)
    except TransportError as exc:
        return {"connected": False, "error": str(exc)}
    # Zenoh hands a session its own puts too: only keys it did not forge came from the run.
    from_run = {k: v for k, v in heard.items() if k not in forged}
    return {
        "connected": True,
        "sent": sent,
        "heard": sum(from_run.values()),
        "heard_target": sum(v for k, v in from_run.items() if f"/world/{target}/" in k),
        "keys": sorted(from_run),
        "setup_replies": len(setup),
    }


if __name__ == "__main__":
    endpoint, run, target = sys.argv[1], sys.argv[2], int(sys.argv[3])
    login = None
    if len(sys.argv) >= 6:
        login = read_credentials(Path(sys.argv[4])).login(sys.argv[5])
        if len(sys.argv) == 7:
            login = Login(login.user, sys.argv[6])
    print(json.dumps(asyncio.run(intrude(endpoint, run, target, Security(login=login)))))
