"""Drive a fleet of `ewam serve` replicas behind a load balancer with
openpi's own client (`openpi-client` from PyPI), several clients at once.

Used by tests/fleet.rs (run with .venv-openpi/bin/python, made by
tools/setup.sh):

    python tools/fleet_client.py HOST PORT CASES.json

CASES.json: {"clients": [[obs, ...], ...], "split": K}, one list of
observations per client, each obs as in tools/openpi_client_check.py.

Each client is a thread with its own `WebsocketClientPolicy` connection:
1. it sends its first K observations on that connection;
2. when every client is done with those, one line
   `{"event": "phase1", "connections": [...]}` goes to stdout and the driver
   waits for a line on stdin (the test kills a replica meanwhile);
3. each client sends the rest on the connection it has; when the connection
   fails (the replica behind it is gone), the failure is recorded, the client
   reconnects (a new `WebsocketClientPolicy`, as a robot would) and sends the
   same observation again, at most 3 tries.

Which replica served a connection is the balancer's `X-Ewam-Upstream`
response header (nginx's `$upstream_addr`: every replica tried, in order).
The last line on stdout is one JSON object:
    {"metadata": {...},
     "connections": [{"client", "number", "upstream", "phase"}],
     "replies": [{"client", "index", "connection", "actions_hex", "shape", "phase"}],
     "drops": [{"client", "index", "connection", "error"}],
     "errors": [str]}
"""

import json
import sys
import threading

import numpy as np
from openpi_client import websocket_client_policy
import websockets.exceptions

sys.dont_write_bytecode = True  # no tools/__pycache__ from the import below
from openpi_client_check import build, jsonable  # noqa: E402

TRIES = 3


class Fleet:
    def __init__(self, host, port, clients, split):
        self.host, self.port = host, port
        self.clients, self.split = clients, split
        self.lock = threading.Lock()
        self.connections, self.replies, self.drops, self.errors = [], [], [], []
        self.metadata = None
        self.phase1 = threading.Barrier(len(clients) + 1)
        self.go = threading.Event()

    def connect(self, client, phase):
        policy = websocket_client_policy.WebsocketClientPolicy(host=self.host, port=self.port)
        upstream = policy._ws.response.headers.get("X-Ewam-Upstream", "")
        with self.lock:
            number = len(self.connections)
            self.connections.append(
                {"client": client, "number": number, "upstream": upstream, "phase": phase}
            )
            if self.metadata is None:
                self.metadata = jsonable(policy.get_server_metadata())
        return policy, number

    def send(self, client, index, state, phase):
        """One observation, reconnecting when the connection is gone."""
        obs = build(self.clients[client][index])
        for _ in range(TRIES):
            if state["policy"] is None:
                state["policy"], state["number"] = self.connect(client, phase)
            try:
                reply = state["policy"].infer(obs)
            except (websockets.exceptions.ConnectionClosed, OSError) as e:
                with self.lock:
                    self.drops.append(
                        {"client": client, "index": index, "connection": state["number"],
                         "error": f"{type(e).__name__}: {e}"}
                    )
                state["policy"] = None
                continue
            actions = reply["actions"]
            assert isinstance(actions, np.ndarray), type(actions)
            with self.lock:
                self.replies.append(
                    {"client": client, "index": index, "connection": state["number"],
                     "actions_hex": actions.astype("<f4").tobytes().hex(),
                     "shape": list(actions.shape), "phase": float(reply["phase"])}
                )
            return
        raise RuntimeError(f"client {client}: observation {index} got no reply in {TRIES} tries")

    def run_client(self, client):
        state = {"policy": None, "number": None}
        waited = False
        try:
            for index in range(self.split):
                self.send(client, index, state, 1)
            self.phase1.wait()
            waited = True
            self.go.wait()
            for index in range(self.split, len(self.clients[client])):
                self.send(client, index, state, 2)
        except Exception as e:  # reported, and the driver exits 1
            with self.lock:
                self.errors.append(f"client {client}: {type(e).__name__}: {e}")
            if not waited:
                self.phase1.abort()

    def run(self):
        threads = [threading.Thread(target=self.run_client, args=(c,)) for c in range(len(self.clients))]
        for t in threads:
            t.start()
        try:
            self.phase1.wait()
            with self.lock:
                line = {"event": "phase1", "connections": list(self.connections)}
            print(json.dumps(line), flush=True)
            sys.stdin.readline()
        except threading.BrokenBarrierError:
            pass
        self.go.set()
        for t in threads:
            t.join()
        return {
            "metadata": self.metadata, "connections": self.connections,
            "replies": self.replies, "drops": self.drops, "errors": self.errors,
        }


def main():
    host, port, cases_path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    with open(cases_path) as f:
        cases = json.load(f)
    out = Fleet(host, port, cases["clients"], cases["split"]).run()
    print(json.dumps(out), flush=True)
    sys.exit(1 if out["errors"] else 0)


if __name__ == "__main__":
    main()
