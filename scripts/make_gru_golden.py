#!/usr/bin/env python3
"""Golden vectors of torch.nn.GRU for tests/memory_models/gru.rs: weights in PyTorch's layout, an input window, the final
hidden state, and the gradients of a fixed linear function of it with respect to every weight and the input.

Usage: .venv-torch/bin/python scripts/make_gru_golden.py > tests/fixtures/gru_torch.json
(`scripts/bench_fb.sh` makes .venv-torch with pip's torch.)
"""
import json

import torch

torch.manual_seed(0)
n, l, i, h = 3, 6, 5, 4
gru = torch.nn.GRU(i, h, num_layers=1, batch_first=True)
x = torch.randn(n, l, i, requires_grad=True)
h0 = torch.randn(1, n, h)
w_out = torch.randn(n, h)
_, h_last = gru(x, torch.zeros(1, n, h))
(h_last[0] * w_out).sum().backward()
_, h_from = gru(x.detach(), h0)  # from a given initial state


def flat(t):
    return [float(v) for v in t.detach().reshape(-1)]


json.dump(
    {
        "torch": torch.__version__,
        "n": n, "l": l, "input": i, "hidden": h,
        "weight_ih": flat(gru.weight_ih_l0), "weight_hh": flat(gru.weight_hh_l0),
        "bias_ih": flat(gru.bias_ih_l0), "bias_hh": flat(gru.bias_hh_l0),
        "x": flat(x), "h0": flat(h0), "w_out": flat(w_out),
        "h_last": flat(h_last[0]), "h_last_from_h0": flat(h_from[0]),
        "grad_weight_ih": flat(gru.weight_ih_l0.grad), "grad_weight_hh": flat(gru.weight_hh_l0.grad),
        "grad_bias_ih": flat(gru.bias_ih_l0.grad), "grad_bias_hh": flat(gru.bias_hh_l0.grad),
        "grad_x": flat(x.grad),
    },
    __import__("sys").stdout,
    indent=None,
)
print()
