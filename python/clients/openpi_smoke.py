"""Smoke test of a dualcot policy server with the real openpi client.

Usage: python openpi_smoke.py HOST PORT [--api-key KEY] [--steps N]

Needs `pip install openpi-client==0.1.2 "numpy<2" typing_extensions`. Connects with
`openpi_client.websocket_client_policy.WebsocketClientPolicy`, prints the server metadata, then
runs N `infer` calls with LIBERO-shaped observations (two 224x224x3 uint8 images, an 8-dim float32
state, a prompt) and prints one machine-readable line per call:

    STEP i shape=(10, 7) dtype=float32 first=<actions[0, 0]> server_timing=<keys>

and `SMOKE OK` at the end. Exits non-zero on any error.
"""

import argparse
import json
import sys

import numpy as np
from openpi_client import websocket_client_policy


def libero_observation(step: int) -> dict:
    rng = np.random.default_rng(step)
    return {
        "observation/image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8),
        "observation/state": np.full((8,), 0.1 * step, dtype=np.float32),
        "prompt": "put the black bowl on the plate",
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("host")
    ap.add_argument("port", type=int)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()

    policy = websocket_client_policy.WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
    meta = policy.get_server_metadata()
    print("METADATA " + json.dumps(meta, sort_keys=True, default=str), flush=True)
    for step in range(args.steps):
        out = policy.infer(libero_observation(step))
        actions = np.asarray(out["actions"])
        timing = sorted(out.get("server_timing", {}).keys())
        print(
            f"STEP {step} shape={actions.shape} dtype={actions.dtype} "
            f"first={float(actions[0, 0]):.4f} server_timing={','.join(timing)}",
            flush=True,
        )
    # A malformed observation must come back as the server's error text (RuntimeError).
    policy_bad = websocket_client_policy.WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
    bad = libero_observation(0)
    bad["observation/state"] = np.zeros((3,), dtype=np.float32)
    try:
        policy_bad.infer(bad)
    except RuntimeError as e:
        print("ERROR_REPORTED " + str(e).splitlines()[-1], flush=True)
    else:
        print("ERROR_NOT_REPORTED", flush=True)
        return 1
    print("SMOKE OK", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
