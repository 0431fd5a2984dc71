"""RoboCasa GR1 tabletop evaluation of a policy server, with starVLA's contract and envelope.

The contract (starVLA's GR1 tabletop evaluation): 24 tasks (6 articulated, 18 rearrangement),
50 episodes each, at most 720 env steps, a chunk of 16 actions predicted and 12 executed before
the next query, success if the task succeeded at any step of the episode. Observation: the ego
view resized to 224x224, the instruction, and the state as sin/cos of the 29 joint positions
(58 values); action: 29 joint targets, split left arm 7, right arm 7, left hand 6, right hand 6,
waist 3 into the env's `action.*` keys.

Transport: starVLA's websocket envelope, which `dualcot serve` answers on the same port as
openpi: `{type: "infer", request_id, payload: {examples: [{image: [ego], lang, state}],
unnorm_key}}` -> `{ok: true, data: {actions: (1, T, 29)}}`; numpy arrays in openpi's msgpack
encoding (`openpi_client.msgpack_numpy`).

It needs the RoboCasa GR1 tabletop environments and their assets (`robocasa` with
`robocasa.utils.gym_utils` registering the `gr1_unified/...` gym ids), which download from the
Hugging Face hub: not possible on machines without internet, where only `--dry-run` works. The
env keys below are the defaults of that gym wrapper; `--image-key`, `--lang-key` and
`--success-key` override them.

    python python/robocasa_gr1_eval.py --tasks PnPCupToDrawerClose --episodes 50 --port 8000
    python python/robocasa_gr1_eval.py --dry-run --port 8000   # packing check, no simulator
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections import deque
from pathlib import Path

ARTICULATED = (
    "PnPCupToDrawerClose",
    "PnPPotatoToMicrowaveClose",
    "PnPMilkToMicrowaveClose",
    "PnPBottleToCabinetClose",
    "PnPWineToCabinetClose",
    "PnPCanToDrawerClose",
)
REARRANGEMENT = tuple(
    f"PosttrainPnPNovelFrom{src}To{dst}SplitA"
    for src, dsts in (
        ("Cuttingboard", ("Basket", "Cardboardbox", "Pan", "Pot", "Tieredbasket")),
        ("Placemat", ("Basket", "Bowl", "Plate", "Tieredshelf")),
        ("Plate", ("Bowl", "Cardboardbox", "Pan", "Plate")),
        ("Tray", ("Cardboardbox", "Plate", "Pot", "Tieredbasket", "Tieredshelf")),
    )
    for dst in dsts
)
TASKS = ARTICULATED + REARRANGEMENT
assert len(TASKS) == 24


def gym_id(task: str) -> str:
    return f"gr1_unified/{task}_GR1ArmsAndWaistFourierHands_Env"


# (env key, joints) in the order the 29-D state and action vectors use
PARTS = (("left_arm", 7), ("right_arm", 7), ("left_hand", 6), ("right_hand", 6), ("waist", 3))
JOINTS = sum(n for _, n in PARTS)
IMAGE_KEY = "video.ego_view_bg_crop_pad_res256_freq20"
LANG_KEY = "annotation.human.coarse_action"


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--tasks", default="all", help="all, articulated, rearrangement, or names/ids")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--max-steps", type=int, default=720)
    ap.add_argument("--chunk", type=int, default=16, help="actions the policy must predict")
    ap.add_argument("--execute", type=int, default=12, help="actions executed per query")
    ap.add_argument("--image-size", type=int, default=224)
    ap.add_argument("--state-encoding", choices=["sincos", "raw"], default="sincos")
    ap.add_argument("--unnorm-key", default=None, help="sent in the payload (starVLA)")
    ap.add_argument("--image-key", default=IMAGE_KEY)
    ap.add_argument("--lang-key", default=LANG_KEY)
    ap.add_argument("--success-key", default="success", help="info key of the env's success flag")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--video-out", type=Path, default=None)
    ap.add_argument("--json-out", type=Path, default=None)
    ap.add_argument(
        "--dry-run",
        type=int,
        nargs="?",
        const=3,
        default=None,
        metavar="QUERIES",
        help="no simulator: send QUERIES (3) synthetic GR1-shaped observations and check the replies",
    )
    args = ap.parse_args(argv)
    for name in ("episodes", "max_steps", "chunk", "execute", "image_size"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.execute > args.chunk:
        ap.error(f"--execute {args.execute} exceeds --chunk {args.chunk}")
    return args


def select_tasks(spec: str) -> list[str]:
    groups = {"all": TASKS, "articulated": ARTICULATED, "rearrangement": REARRANGEMENT}
    if spec in groups:
        return list(groups[spec])
    out = []
    for part in spec.split(","):
        part = part.strip()
        if part.isdigit() and int(part) < len(TASKS):
            out.append(TASKS[int(part)])
        elif part in TASKS:
            out.append(part)
        else:
            raise SystemExit(f"error: --tasks: `{part}` is not a task name or an id 0..{len(TASKS) - 1}")
    return out


# ---------------------------------------------------------------------------------------------
# Packing: env observation -> starVLA example, predicted 29-D action -> env action dict
# ---------------------------------------------------------------------------------------------


def joint_positions(obs: dict):
    """The 29 joint positions in PARTS order; leading batch/time axes of size 1 are dropped."""
    import numpy as np

    parts = []
    for name, n in PARTS:
        key = f"state.{name}"
        if key not in obs:
            raise KeyError(f"observation has no `{key}` (keys: {sorted(obs)})")
        v = np.asarray(obs[key], dtype=np.float64).reshape(-1)
        if v.shape != (n,):
            raise ValueError(f"`{key}` has {v.size} values, expected {n}")
        parts.append(v)
    return np.concatenate(parts)


def encode_state(q, encoding: str):
    """sincos: [sin, cos] of each part's joints, parts in order (58 values); raw: q (29)."""
    import numpy as np

    if encoding == "raw":
        return q.astype(np.float32)
    out, i = [], 0
    for _, n in PARTS:
        out += [np.sin(q[i : i + n]), np.cos(q[i : i + n])]
        i += n
    return np.concatenate(out).astype(np.float32)


def ego_image(obs: dict, key: str, size: int):
    """The ego view as size x size uint8 RGB (bilinear, as starVLA resizes)."""
    import numpy as np
    from PIL import Image

    if key not in obs:
        raise KeyError(f"observation has no `{key}` (keys: {sorted(obs)})")
    img = np.asarray(obs[key])
    while img.ndim > 3 and img.shape[0] == 1:
        img = img[0]
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"`{key}` has shape {img.shape}, expected (H, W, 3)")
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8) if img.dtype.kind == "f" else img.astype(np.uint8)
    if img.shape[:2] != (size, size):
        img = np.asarray(Image.fromarray(img).resize((size, size), resample=Image.BILINEAR))
    return np.ascontiguousarray(img)


def instruction(obs: dict, key: str, fallback: str) -> str:
    v = obs.get(key, fallback)
    if not isinstance(v, str):
        v = list(v)[0] if len(v) else fallback
    return str(v)


def check_layout(meta: dict) -> bool:
    """The server's metadata (`image_keys`, `state_keys`, as `dualcot serve` announces them)
    against what GR1 gives: one ego view and the joint state. Returns whether to send the state;
    a server that names no keys gets both."""
    image_keys = meta.get("image_keys")
    if image_keys is not None and len(image_keys) != 1:
        raise SystemExit(
            f"error: the server's policy takes {len(image_keys)} images ({', '.join(image_keys)});"
            " RoboCasa GR1 gives one ego view"
        )
    state_keys = meta.get("state_keys")
    return state_keys is None or len(state_keys) > 0


def example(obs: dict, args, lang: str) -> dict:
    ex = {
        "image": [ego_image(obs, args.image_key, args.image_size)],
        "lang": lang,
    }
    if args.send_state:
        ex["state"] = encode_state(joint_positions(obs), args.state_encoding)
    return ex


def split_action(a) -> dict:
    """A 29-D action as the env's `action.<part>` arrays."""
    import numpy as np

    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.size < JOINTS:
        raise ValueError(f"action has {a.size} values, expected {JOINTS}")
    out, i = {}, 0
    for name, n in PARTS:
        out[f"action.{name}"] = a[i : i + n]
        i += n
    return out


# ---------------------------------------------------------------------------------------------
# starVLA websocket envelope
# ---------------------------------------------------------------------------------------------


class StarVlaClient:
    def __init__(self, host: str, port: int, api_key: str | None, timeout: float = 120.0):
        import websockets.sync.client
        from openpi_client import msgpack_numpy

        self._np = msgpack_numpy
        self._ids = itertools.count()
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        deadline = time.monotonic() + timeout
        while True:
            try:
                self._ws = websockets.sync.client.connect(
                    f"ws://{host}:{port}", compression=None, max_size=None, additional_headers=headers
                )
                break
            except OSError as e:
                if time.monotonic() > deadline:
                    raise SystemExit(f"error: no policy server at ws://{host}:{port}: {e}") from None
                time.sleep(1.0)
        self.metadata = msgpack_numpy.unpackb(self._ws.recv())

    def infer(self, examples: list[dict], unnorm_key: str | None):
        import numpy as np

        request_id = f"req-{next(self._ids)}"
        payload = {"examples": examples}
        if unnorm_key is not None:
            payload["unnorm_key"] = unnorm_key
        msg = {"type": "infer", "request_id": request_id, "payload": payload}
        self._ws.send(self._np.packb(msg))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise RuntimeError(f"policy server error: {reply}")
        reply = self._np.unpackb(reply)
        if not reply.get("ok", False):
            raise RuntimeError(f"policy server error: {reply.get('error', reply)}")
        if reply.get("request_id") != request_id:
            raise RuntimeError(f"reply for {reply.get('request_id')!r}, sent {request_id!r}")
        actions = np.asarray(reply["data"]["actions"], dtype=np.float64)
        if actions.ndim != 3 or actions.shape[0] != len(examples):
            raise RuntimeError(f"`data.actions` has shape {actions.shape}, expected ({len(examples)}, T, D)")
        return actions

    def close(self):
        self._ws.close()


def chunk_plan(actions, args) -> deque:
    """The first `--execute` actions of a (T, D) chunk as env action dicts."""
    import numpy as np

    if actions.shape[0] < args.chunk or actions.shape[1] < JOINTS:
        raise RuntimeError(
            f"chunk of shape {actions.shape}: the contract needs {args.chunk} steps (--chunk) of "
            f"{JOINTS} values"
        )
    if not np.all(np.isfinite(actions)):
        raise RuntimeError("server returned non-finite actions")
    return deque(split_action(a) for a in actions[: args.execute])


# ---------------------------------------------------------------------------------------------
# Runs
# ---------------------------------------------------------------------------------------------


def synthetic_obs(i: int, args) -> dict:
    """An observation shaped like the env's (leading time axis of 1 included)."""
    import numpy as np

    rng = np.random.default_rng(i)
    obs = {args.image_key: rng.integers(0, 256, size=(1, 256, 256, 3), dtype=np.uint8)}
    j = 0
    for name, n in PARTS:
        obs[f"state.{name}"] = (0.1 * (np.arange(j, j + n) + i) - 1.0).reshape(1, n)
        j += n
    obs[args.lang_key] = ["pick the cup and place it in the drawer"]
    return obs


def dry_run(client: StarVlaClient, args) -> int:
    for i in range(args.dry_run):
        obs = synthetic_obs(i, args)
        ex = example(obs, args, instruction(obs, args.lang_key, ""))
        actions = client.infer([ex], args.unnorm_key)[0]
        plan = chunk_plan(actions, args)
        first = plan[0]
        print(
            "DRYRUN "
            + json.dumps(
                {
                    "query": i,
                    "image_shape": list(ex["image"][0].shape),
                    "state": [float(x) for x in ex["state"]],
                    "lang": ex["lang"],
                    "chunk_shape": list(actions.shape),
                    "executed": len(plan),
                    "first_action": {k: [float(x) for x in v] for k, v in first.items()},
                    "first_row": [float(x) for x in actions[0]],
                }
            ),
            flush=True,
        )
    print("DRYRUN OK", flush=True)
    return 0


def run_episode(env, client, args, seed: int, task: str) -> dict:
    obs, info = env.reset(seed=seed)
    lang = instruction(obs, args.lang_key, task)
    plan: deque = deque()
    frames, queries, infer_s, env_s, success, steps = [], 0, 0.0, 0.0, False, 0
    while steps < args.max_steps:
        if not plan:
            ex = example(obs, args, lang)
            if args.video_out is not None:
                frames.append(ex["image"][0])
            t0 = time.perf_counter()
            actions = client.infer([ex], args.unnorm_key)[0]
            infer_s += time.perf_counter() - t0
            queries += 1
            plan = chunk_plan(actions, args)
        t0 = time.perf_counter()
        obs, _, terminated, truncated, info = env.step(plan.popleft())
        env_s += time.perf_counter() - t0
        steps += 1
        success = success or bool(info.get(args.success_key, False))
        if success or terminated or truncated:
            break
    return {
        "success": success,
        "steps": steps,
        "queries": queries,
        "infer_ms": 1e3 * infer_s / max(queries, 1),
        "env_step_ms": 1e3 * env_s / max(steps, 1),
        "frames": frames,
    }


def evaluate(client: StarVlaClient, args) -> int:
    try:
        import gymnasium as gym
        import robocasa.utils.gym_utils  # noqa: F401  (registers the gr1_unified/* ids)
    except ImportError as e:
        raise SystemExit(
            f"error: RoboCasa GR1 tabletop environments are not installed ({e}); see docs/serving.md, "
            "or use --dry-run"
        ) from None
    results = []
    for task in select_tasks(args.tasks):
        env = gym.make(gym_id(task), enable_render=True)
        try:
            for ep in range(args.episodes):
                t0 = time.perf_counter()
                r = run_episode(env, client, args, args.seed + ep, task)
                frames = r.pop("frames")
                r.update(task=task, episode=ep, seconds=time.perf_counter() - t0)
                if args.video_out is not None and frames:
                    import imageio

                    args.video_out.mkdir(parents=True, exist_ok=True)
                    tag = "success" if r["success"] else "failure"
                    path = args.video_out / f"{task}_ep{ep:02d}_{tag}.mp4"
                    imageio.mimwrite(path, frames, fps=max(1, 20 // args.execute))
                    r["video"] = str(path)
                results.append(r)
                print("EPISODE " + json.dumps(r), flush=True)
        finally:
            env.close()
    per_task = {}
    for r in results:
        t = per_task.setdefault(r["task"], [0, 0])
        t[0] += r["success"]
        t[1] += 1
    summary = {
        "episodes": len(results),
        "success_rate": sum(r["success"] for r in results) / max(len(results), 1),
        "per_task": {k: s / n for k, (s, n) in per_task.items()},
        "chunk": args.chunk,
        "execute": args.execute,
        "max_steps": args.max_steps,
    }
    print("SUMMARY " + json.dumps(summary), flush=True)
    if args.json_out is not None:
        args.json_out.write_text(json.dumps({"summary": summary, "episodes": results}, indent=2))
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    client = StarVlaClient(args.host, args.port, args.api_key)
    print("METADATA " + json.dumps(client.metadata, sort_keys=True, default=str), flush=True)
    args.send_state = check_layout(client.metadata)
    try:
        return dry_run(client, args) if args.dry_run is not None else evaluate(client, args)
    finally:
        client.close()


if __name__ == "__main__":
    sys.exit(main())
