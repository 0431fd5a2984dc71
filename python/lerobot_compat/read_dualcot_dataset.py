"""Opens a dataset directory with stock LeRobot and prints a few items (see README.md); the last
line is those items as JSON: vectors and scalars as lists and numbers, images as their shape and
per-channel means (in [0, 1])."""
import json
import sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]
# torchcodec: LeRobot's default video decoder (its pyav path needs torchvision < 0.26)
ds = LeRobotDataset("local/dualcot-check", root=root, video_backend="torchcodec")
print("episodes", ds.meta.total_episodes, "frames", len(ds), "fps", ds.fps)


def plain(v):
    if not hasattr(v, "shape"):
        return v
    if v.ndim == 3:
        return {"shape": list(v.shape), "channel_means": v.float().mean(dim=(1, 2)).tolist()}
    return v.tolist()


items = {}
for i in [0, 5, len(ds) - 1]:
    item = ds[i]
    print(i, {k: (tuple(v.shape) if hasattr(v, "shape") else v) for k, v in item.items()})
    items[str(i)] = {k: plain(v) for k, v in item.items()}
print(json.dumps({"episodes": ds.meta.total_episodes, "frames": len(ds), "fps": ds.fps, "items": items}))
