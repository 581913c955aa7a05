"""Writes a copy of an ONNX model whose batch dimension (the first of every graph input and
output) is symbolic, so that one session call takes several images.

usage: dynamic_batch.py IN.onnx OUT.onnx
"""
import sys

import onnx

m = onnx.load(sys.argv[1])
for v in list(m.graph.input) + list(m.graph.output):
    v.type.tensor_type.shape.dim[0].dim_param = 'batch'
onnx.checker.check_model(m)
onnx.save(m, sys.argv[2])
