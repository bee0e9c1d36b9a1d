"""Drive `ewam serve` with openpi's own client (`openpi-client` from PyPI).

Used by tests/serve.rs and tests/serve_vl.rs (run with .venv-openpi/bin/python, made by
tools/setup.sh):

    python tools/openpi_client_check.py HOST PORT CASES.json

CASES.json: {"good": [obs, ...], "bad": [{"obs": obs, "expect": "substring"}, ...],
             "concurrent": [[obs, ...], [obs, ...], ...]}   ("concurrent" optional)
where obs maps observation keys to
    {"dtype": "<f4", "shape": [..], "hex": "..."}   a NumPy array
    {"npgeneric": "<i8", "value": 3}                a NumPy scalar
    {"int": 3}                                      a plain Python int
    {"str": "pick up the block"}                    a Python str (`prompt`)
Images (`observation/image`, uint8 [H, W, 3]) are arrays like any other.
Every array is rebuilt with NumPy and packed by the client itself
(openpi_client.msgpack_numpy), so this checks the wire format from the
Python side. Prints one JSON object on stdout:
    {"metadata": {...}, "good": [{"actions_hex", "shape", "dtype", "phase", "server_timing"
              [, "subtask_tokens", "subtask"]}],
     "bad": [{"error": str, "close_code": int}], "after_bad": [...same as good...],
     "concurrent": [[...same as good...], ...]}
"concurrent" lists run at the same time, one client (and thread) per list, each
sending its observations in order (so the server can batch them).
"""

import json
import sys
import threading

import numpy as np
from openpi_client import websocket_client_policy
import websockets.exceptions


def build(obs):
    out = {}
    for key, spec in obs.items():
        if "hex" in spec:
            dtype = np.dtype(spec["dtype"])
            arr = np.frombuffer(bytes.fromhex(spec["hex"]), dtype=dtype)
            out[key] = arr.reshape(spec["shape"]).copy()
        elif "npgeneric" in spec:
            out[key] = np.dtype(spec["npgeneric"]).type(spec["value"])
        elif "str" in spec:
            out[key] = str(spec["str"])
        else:
            out[key] = int(spec["int"])
    return out


def result(reply):
    actions = reply["actions"]
    assert isinstance(actions, np.ndarray), type(actions)
    return {
        "actions_hex": actions.astype("<f4").tobytes().hex(),
        "shape": list(actions.shape),
        "dtype": actions.dtype.str,
        "phase": float(reply["phase"]),
        "server_timing": {k: float(v) for k, v in reply["server_timing"].items()},
        # Post-trained models' subtask decoder (absent otherwise).
        **({"subtask_tokens": [int(t) for t in reply["subtask_tokens"]]} if "subtask_tokens" in reply else {}),
        **({"subtask": str(reply["subtask"])} if "subtask" in reply else {}),
    }


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (bytes, bytearray)):
        return x.hex()
    return x


def main():
    host, port, cases_path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    with open(cases_path) as f:
        cases = json.load(f)
    out = {"good": [], "bad": [], "after_bad": []}

    client = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    meta = client.get_server_metadata()
    assert isinstance(meta, dict), type(meta)
    out["metadata"] = jsonable(meta)
    for obs in cases["good"]:
        out["good"].append(result(client.infer(build(obs))))

    for case in cases["bad"]:
        bad = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
        try:
            bad.infer(build(case["obs"]))
        except RuntimeError as e:
            error = str(e)
        else:
            raise AssertionError("a bad observation got a reply")
        assert case["expect"] in error, (case["expect"], error)
        # The close that follows the error frame.
        try:
            bad._ws.recv()
        except websockets.exceptions.ConnectionClosed as e:
            code = e.rcvd.code if e.rcvd is not None else None
        else:
            raise AssertionError("the connection stayed open after an error")
        out["bad"].append({"error": error, "close_code": code})
        # A fresh connection still works.
        fresh = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
        out["after_bad"].append(result(fresh.infer(build(cases["good"][0]))))

    # The first connection was not disturbed.
    out["after_bad"].append(result(client.infer(build(cases["good"][-1]))))

    lists = cases.get("concurrent", [])
    answers = [None] * len(lists)
    errors = []
    # Connect every client first, so their requests meet at the server.
    clients = [
        websocket_client_policy.WebsocketClientPolicy(host=host, port=port) for _ in lists
    ]
    start = threading.Barrier(len(lists)) if lists else None

    def drive(i):
        try:
            start.wait()
            answers[i] = [result(clients[i].infer(build(o))) for o in lists[i]]
        except Exception as e:  # reported after the join
            errors.append(f"concurrent client {i}: {e!r}")

    threads = [threading.Thread(target=drive, args=(i,)) for i in range(len(lists))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise AssertionError("; ".join(errors))
    out["concurrent"] = answers
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
