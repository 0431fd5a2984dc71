"""Opens a dataset directory with stock LeRobot and prints a few items (see README.md)."""
import sys
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]
ds = LeRobotDataset("local/dualcot-check", root=root, video_backend="pyav")
print("episodes", ds.meta.total_episodes, "frames", len(ds), "fps", ds.fps)
for i in [0, 5, len(ds) - 1]:
    item = ds[i]
    print(i, {k: (tuple(v.shape) if hasattr(v, "shape") else v) for k, v in item.items()})
