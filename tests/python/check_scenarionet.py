"""Checks a folder of ScenarioNet scenarios with MetaDrive's own ScenarioDescription.

The module `metadrive.scenario.scenario_description` needs numpy and scipy only, but the
`metadrive` package's `__init__` imports the whole simulator (panda3d, pygame, gymnasium: about
1 GB with their dependencies). So the wheel is installed without its dependencies and its
package folders are registered as plain namespaces here: the code that runs is MetaDrive's
own `ScenarioDescription`, unmodified, without the simulator around it.

For the folder given: reads `dataset_summary.pkl` and `dataset_mapping.pkl` as MetaDrive's
`read_dataset_summary` does, loads every scenario file with `pickle`, runs
`ScenarioDescription.sanity_check(..., check_self_type=True, valid_check=True)`, computes its
summaries (`update_summaries`), moves it to the ego's first position in place
(`centralize_to_ego_car_initial_position`, which needs writable arrays) on a copy, and prints
one JSON object: per file, the tracks' states as lists, the metadata, the summary entry.
Exits 1 when a check fails.
"""

import copy
import importlib.util
import json
import math
import os
import pickle
import sys
import types


def import_scenario_description():
    spec = importlib.util.find_spec("metadrive")
    root = spec.submodule_search_locations[0]
    for name in ("metadrive", "metadrive.utils", "metadrive.scenario"):
        module = types.ModuleType(name)
        module.__path__ = [os.path.join(root, *name.split(".")[1:])]
        sys.modules[name] = module
    from metadrive.scenario.scenario_description import ScenarioDescription

    return ScenarioDescription


def to_json(v):
    import numpy as np

    if isinstance(v, np.ndarray):
        return {"dtype": str(v.dtype), "shape": list(v.shape), "data": v.tolist()}
    if isinstance(v, dict):
        return {str(k): to_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_json(x) for x in v]
    if isinstance(v, set):
        return sorted(to_json(x) for x in v)
    if isinstance(v, float) and not math.isfinite(v):
        # The summaries hold -inf where there is nothing to measure (no map): JSON has no
        # infinities.
        return str(v)
    return v


def main(folder):
    SD = import_scenario_description()
    with open(os.path.join(folder, SD.DATASET.SUMMARY_FILE), "rb") as f:
        summary = pickle.load(f)
    with open(os.path.join(folder, SD.DATASET.MAPPING_FILE), "rb") as f:
        mapping = pickle.load(f)
    assert set(summary) == set(mapping), (sorted(summary), sorted(mapping))
    report = {}
    for name in sorted(summary):
        assert SD.is_scenario_file(name), name
        path = os.path.join(folder, mapping[name], name)
        with open(path, "rb") as f:
            data = pickle.load(f)
        SD.sanity_check(data, check_self_type=True, valid_check=True)
        sd = SD(data)
        SD.update_summaries(sd)
        sdc = sd.get_sdc_track()
        moved = SD.centralize_to_ego_car_initial_position(copy.deepcopy(sd))
        first = moved[SD.TRACKS][sd[SD.METADATA][SD.SDC_ID]]["state"]["position"][0]
        assert abs(first[0]) < 1e-9 and abs(first[1]) < 1e-9, first
        report[name] = {
            "id": data[SD.ID],
            "length": data[SD.LENGTH],
            "sdc_type": sdc[SD.TYPE],
            "metadata": to_json(data[SD.METADATA]),
            "tracks": to_json(data[SD.TRACKS]),
            "number_summary": to_json(sd[SD.METADATA][SD.SUMMARY.NUMBER_SUMMARY]),
            "summary_entry": to_json(summary[name]),
        }
    json.dump(report, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
