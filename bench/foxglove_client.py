"""A Foxglove WebSocket client for bench_realtime.py --live: subscribes to every channel, counts messages.

    python bench/foxglove_client.py ws://127.0.0.1:PORT

Runs in its own process (like the Foxglove app would), so its work is not the
session's. On SIGTERM it prints the number of messages received and exits.
"""

from __future__ import annotations

import json
import signal
import sys

from websockets.sync.client import connect


def main(url: str) -> None:
    received = 0
    stop = []
    signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
    with connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        next_id = 1
        while not stop:
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                break
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    subs = [{"id": next_id + i, "channelId": ch["id"]} for i, ch in enumerate(m["channels"])]
                    next_id += len(subs)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif msg[0] == 0x01:
                received += 1
    print(received, flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
