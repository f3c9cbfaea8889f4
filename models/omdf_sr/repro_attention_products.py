#!/usr/bin/env python3
"""The smallest reproduction of where the lite OmDF-SR network's time goes in tract: the spatial
attention products of one 328x248 tile as single-operator ONNX graphs, beside one dense product
with the same multiply-adds, timed in onnxruntime (this script) and in tract
(`cargo bench -p models --bench sr_ops -- FILE.onnx 9`). docs/sr-speed.md has the figures.

    python models/omdf_sr/repro_attention_products.py --out /tmp/attn [--threads 1]

Graphs (B windows of N = 64 tokens of C channels; 1271 windows of 16 channels is the lite tile,
318 of 32 the same tile folded by 2 at 32 channels):
  qk_B_C     Q K^T:   [B, N, C] x [B, C, N] -> [B, N, N]
  qkt_B_C    Q K^T with K given as [B, N, C] and transposed in the graph (as the export has it)
  av_B_C     A V:     [B, N, N] x [B, N, C] -> [B, N, C]
  dense_B_C  [B*N, C] x [C, N] with a constant right side: Q K^T's multiply-adds in one product
"""
import argparse
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

N = 64


def graph(path: Path, inputs, nodes, outputs, inits=()):
    g = helper.make_graph(nodes, path.stem, inputs, outputs, initializer=list(inits))
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path


def write(out: Path, b: int, c: int):
    def vi(name, shape):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)

    w = helper.make_tensor("w", TensorProto.FLOAT, [c, N], np.random.default_rng(0).random(c * N, dtype=np.float32))
    return [
        graph(out / f"qk_{b}_{c}.onnx", [vi("q", [b, N, c]), vi("kt", [b, c, N])],
              [helper.make_node("MatMul", ["q", "kt"], ["a"])], [vi("a", [b, N, N])]),
        graph(out / f"qkt_{b}_{c}.onnx", [vi("q", [b, N, c]), vi("k", [b, N, c])],
              [helper.make_node("Transpose", ["k"], ["kt"], perm=[0, 2, 1]),
               helper.make_node("MatMul", ["q", "kt"], ["a"])], [vi("a", [b, N, N])]),
        graph(out / f"av_{b}_{c}.onnx", [vi("a", [b, N, N]), vi("v", [b, N, c])],
              [helper.make_node("MatMul", ["a", "v"], ["o"])], [vi("o", [b, N, c])]),
        graph(out / f"dense_{b}_{c}.onnx", [vi("x", [b * N, c])],
              [helper.make_node("MatMul", ["x", "w"], ["y"])], [vi("y", [b * N, N])], [w]),
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for the ONNX files")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--runs", type=int, default=9)
    args = ap.parse_args()
    import onnxruntime as ort

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    for b, c in ((1271, 16), (318, 32)):
        macs = b * N * N * c
        for path in write(out, b, c):
            so = ort.SessionOptions()
            so.intra_op_num_threads = args.threads
            so.inter_op_num_threads = 1
            sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
            feed = {i.name: rng.random(i.shape, dtype=np.float32) for i in sess.get_inputs()}
            sess.run(None, feed)
            ms = []
            for _ in range(args.runs):
                t = time.perf_counter()
                sess.run(None, feed)
                ms.append((time.perf_counter() - t) * 1e3)
            med = sorted(ms)[len(ms) // 2]
            print(f"onnxruntime {path}: {med:.2f} ms (median of {args.runs}, {args.threads} thread(s)), "
                  f"{macs / 1e6:.1f} M multiply-adds -> {macs / med / 1e6:.2f} GMAC/s", flush=True)


if __name__ == "__main__":
    main()
