"""Ideal perception: the real binary's geometry, filter and control, with segmentation made
trivially exact, to measure what the rest of the chain costs.

:func:`ideal_scenario` turns any scenario into one where the leader is uniformly dark (gray 0.1,
opaque propeller discs) over a flat mid-gray background (0.5), with no clutter and no sensor
noise, so a pixel is darker than 0.3 exactly when the leader covers at least half of it.
:func:`write_threshold_model` writes an ONNX "segmenter" with the model's interface (input
``frame`` [1, 1, H, W], output ``heatmap``) computing ``relu(100 * (0.3085 - x))``, which
reaches the binary's threshold h_m = 0.85 exactly at x = 0.3. The binary then runs unchanged:
its localisation error is that of range from area (the silhouette's apparent area changes with
the viewing angle and perspective, which the binary's front/side/top area model, followerml.forward,
follows only approximately), of the centroid as
position, and of the Kalman filter's lag; its track error adds the control law's. A CNN cannot
do better than this on these paths, so it separates "the network" from "the rest".

Like a shipped model, the threshold model carries its own fitted range model
(``follower.range_model``, from :data:`RANGE_FIT`, the committed report of ``followerml
rangefit OUT/ideal_threshold.onnx --ideal --airframe procedural``: renders in this look), so
the binary's ``inference.range_model = "model"`` runs with exact segmentation too; ``"area"``
is range from area with gain 1.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from .scenario import BackgroundSpec, ClutterSpec, Scenario

from followerml.render import EXACT_LOOK_BACKGROUND_GRAY as BACKGROUND_GRAY
from followerml.render import EXACT_LOOK_LEADER_GRAY as LEADER_GRAY

CUT = (LEADER_GRAY + BACKGROUND_GRAY) / 2  # half coverage
RANGE_FIT = Path(__file__).resolve().parents[2] / "benches" / "sim" / "range_fit_ideal_threshold.json"
GAIN = 100.0
H_M = 0.85


def ideal_scenario(sc: Scenario) -> Scenario:
    ld = dataclasses.replace(sc.leader, airframe="procedural", prop_opacity=1.0, body_gray=LEADER_GRAY,
                             arm_gray=LEADER_GRAY, motor_gray=LEADER_GRAY, prop_gray=LEADER_GRAY,
                             gear_gray=LEADER_GRAY)
    cam = dataclasses.replace(sc.camera, noise_sigma=0.0, gain=1.0, offset=0.0)
    return dataclasses.replace(sc, leader=ld, camera=cam, background=BackgroundSpec(kind="flat", gray=BACKGROUND_GRAY),
                               clutter=ClutterSpec())


def write_threshold_model(path: Path, width: int = 96, height: int = 72, range_model: bool = True) -> Path:
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.array([[[[-GAIN]]]], np.float32), "w")
    b = numpy_helper.from_array(np.array([GAIN * CUT + H_M], np.float32), "b")
    nodes = [helper.make_node("Conv", ["frame", "w", "b"], ["c"], kernel_shape=[1, 1]),
             helper.make_node("Relu", ["c"], ["heatmap"])]
    g = helper.make_graph(nodes, "ideal_threshold",
                          [helper.make_tensor_value_info("frame", TensorProto.FLOAT, [1, 1, height, width])],
                          [helper.make_tensor_value_info("heatmap", TensorProto.FLOAT, [1, 1, height, width])],
                          [w, b])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(path))
    if range_model and RANGE_FIT.is_file():
        import json

        from followerml import rangefit

        rangefit.write_model(path, json.loads(RANGE_FIT.read_text())["procedural"]["model"], rangefit.RANGE_MODEL_KEY)
    return path
