#!/usr/bin/env python3
"""Writes wrong-shape.onnx: a valid ONNX graph (Identity, float32 [1, 1, 8, 8]) that breaks the
depth-model contract (it wants [1, 3, H, W]), for the start-up error test."""
from pathlib import Path

import onnx
from onnx import TensorProto, helper

x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 8, 8])
y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, 8, 8])
graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "wrong_shape", [x], [y])
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
model.ir_version = 8
onnx.checker.check_model(model)
onnx.save(model, str(Path(__file__).with_name("wrong-shape.onnx")))
