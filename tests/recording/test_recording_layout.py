"""The Foxglove layout in the repo points at topics and fields the recorder really writes."""

from __future__ import annotations

import json
from pathlib import Path

from test_recording_roundtrip import DESIGN_TOPICS

from cellctl.recording import topics as tp

LAYOUT = Path(__file__).resolve().parents[2] / "config" / "foxglove" / "cellctl-layout.json"


def _leaves(node: object) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert isinstance(node, dict)
    return _leaves(node["first"]) + _leaves(node["second"])


def test_layout_panels_topics_and_paths_exist() -> None:
    doc = json.loads(LAYOUT.read_text())
    cfg = doc["configById"]
    assert sorted(_leaves(doc["layout"])) == sorted(cfg)
    kinds = sorted(k.split("!")[0] for k in cfg)
    assert kinds == ["3D", "Image", "Image", "Image", "RosOut", "StateTransitions"]
    used: set[str] = set()
    for key, panel in cfg.items():
        if key.startswith("Image!"):
            used.add(panel["imageMode"]["imageTopic"])
            assert panel["imageMode"]["annotations"]
            used |= set(panel["imageMode"]["annotations"])
        elif key.startswith("3D!"):
            assert panel["followTf"] == tp.ROOT_FRAME
            used |= set(panel["topics"])
            assert panel["topics"][tp.VISION_SCENE]["visible"]
        elif key.startswith("RosOut!"):
            used.add(panel["topicToRender"])
        elif key.startswith("StateTransitions!"):
            classes = {tp.STATE: tp.CellState, tp.FAULT: tp.Fault}
            for p in panel["paths"]:
                topic, field = p["value"].split(".", 1)
                used.add(topic)
                assert field in classes[topic].DESCRIPTOR.fields_by_name
    assert used <= set(DESIGN_TOPICS), used - set(DESIGN_TOPICS)
    assert {tp.camera_image(c) for c in ("cam0", "cam1", "cam2")} <= used
