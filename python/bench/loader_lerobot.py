"""Stock LeRobot's loader on a dataset directory: `LeRobotDataset` (its default video backend,
torchcodec) + a torch `DataLoader`, shuffled batches with the action window `dualcot bench
loader` uses, timed per batch. Prints one JSON object last:
{"lerobot", "workers", "batches", "samples_per_s", "p90_batch_ms"}.

    python loader_lerobot.py ROOT --batch-size 32 --horizon 7 --workers 2 --batches 60 --seed 1
"""
import argparse
import json
import time

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
import lerobot

p = argparse.ArgumentParser()
p.add_argument("root")
p.add_argument("--batch-size", type=int, default=32)
p.add_argument("--horizon", type=int, default=7)
p.add_argument("--workers", type=int, default=2)
p.add_argument("--batches", type=int, default=60)
p.add_argument("--seed", type=int, default=1)
a = p.parse_args()

torch.set_num_threads(1)
probe = LeRobotDataset("local/bench", root=a.root)
fps = probe.fps
ds = LeRobotDataset(
    "local/bench",
    root=a.root,
    delta_timestamps={"action": [k / fps for k in range(a.horizon)]},
)
g = torch.Generator().manual_seed(a.seed)
loader = torch.utils.data.DataLoader(
    ds,
    batch_size=a.batch_size,
    shuffle=True,
    num_workers=a.workers,
    generator=g,
    drop_last=True,
    persistent_workers=False,
)
# the first batch waits for the workers to start: timing begins after it, as dualcot's does
times = []
samples = 0
it = iter(loader)
next(it)
start = last = time.perf_counter()
for i, batch in enumerate(it):
    now = time.perf_counter()
    times.append((now - last) * 1e3)
    last = now
    samples += batch["action"].shape[0]
    if i + 1 >= a.batches:
        break
total = time.perf_counter() - start
times.sort()
p90 = times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))]
print(json.dumps({
    "lerobot": lerobot.__version__,
    "workers": a.workers,
    "batches": len(times),
    "samples_per_s": samples / total,
    "p90_batch_ms": p90,
}))
