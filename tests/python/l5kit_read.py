"""Reads a Lyft-format zarr with l5kit's own ChunkedDataset and prints what it saw as JSON.

l5kit is installed without its dependencies (`pip install --no-deps l5kit`, as `.ci/run`
does): its package `__init__` pulls in torch and the map API, which reading a dataset does not
need, so the three modules ChunkedDataset is made of (zarr_dataset, filter, labels) are loaded
from the installed package directly. Needs numpy, `zarr<3` and prettytable.

usage: l5kit_read.py DATASET
"""

import importlib.util
import json
import os
import sys
import types


def load_l5kit_data():
    spec = importlib.util.find_spec("l5kit")
    if spec is None or not spec.submodule_search_locations:
        sys.exit("l5kit is not installed (python3 -m pip install --no-deps l5kit)")
    root = list(spec.submodule_search_locations)[0]
    for name, path in [("l5kit", root), ("l5kit.data", os.path.join(root, "data"))]:
        module = types.ModuleType(name)
        module.__path__ = [path]
        sys.modules[name] = module
    loaded = None
    for name in ["labels", "filter", "zarr_dataset"]:
        full = "l5kit.data." + name
        s = importlib.util.spec_from_file_location(full, os.path.join(root, "data", name + ".py"))
        loaded = importlib.util.module_from_spec(s)
        sys.modules[full] = loaded
        s.loader.exec_module(loaded)
    return loaded


def main():
    zarr_dataset = load_l5kit_data()
    ds = zarr_dataset.ChunkedDataset(sys.argv[1]).open()
    scenes = []
    for s in ds.scenes:
        lo, hi = (int(v) for v in s["frame_index_interval"])
        frames = ds.frames[lo:hi]
        agents = []
        for f in frames:
            a0, a1 = (int(v) for v in f["agent_index_interval"])
            agents.append(
                [
                    [int(a["track_id"]), float(a["centroid"][0]), float(a["centroid"][1])]
                    for a in ds.agents[a0:a1]
                ]
            )
        scenes.append(
            {
                "host": str(s["host"]),
                "frames": hi - lo,
                "ego": [[float(f["ego_translation"][0]), float(f["ego_translation"][1])] for f in frames],
                "agents": agents,
            }
        )
    print(
        json.dumps(
            {
                "scenes": scenes,
                "dtypes": [str(ds.scenes.dtype), str(ds.frames.dtype), str(ds.agents.dtype)],
                "attrs": dict(ds.root.attrs),
            }
        )
    )


if __name__ == "__main__":
    main()
