"""Peer for deepfly-train's model bench: the paper's 51-layer ResNet (§4.1) in PyTorch CPU.

usage: model_torch.py FORWARDS STEPS [THREADS [WEIGHTS.safetensors INPUT.f32]]

The same network as crates/train/src/model.rs (ResNetConfig defaults): conv 7x7/2 (no bias)
+ BN + ReLU, max pool 3x3/2 pad 1, bottlenecks 3-4-6-3 with widths 16/24/32/48 and outputs
64/96/128/64 (stride on the first 1x1 and the projection), average pool 7x7/1, fc 100 + ReLU,
fc 12. Times FORWARDS forward passes at batch 1 (eval mode, no grad) and STEPS training steps
at batch 6 (Caffe's Euclidean loss, SGD momentum 0.9, weight decay 1e-4) on 640x368 inputs,
after one warm-up each, with THREADS threads (default 2), and prints one JSON line: every
time in ms and the trainable parameter count (the Rust bench checks it equals its own).

With WEIGHTS (an export of `dftrain export` / deepfly-train's `export_net`) and INPUT (a
640x368 map as little-endian float32, row-major), the timed network carries those weights
and the line also holds its outputs on INPUT, for the bench to cross-check against dfinfer's
lean runtime.

BENCH_TORCH_DEVICE (default cpu) names the torch device, `cuda` on a GPU machine (the GPU step
of the bench, bench/gpu.sh): the times then wait for the GPU (torch.cuda.synchronize), in
strict float32 (no TF32), as Burn computes, and the line names the device.
"""
import json
import os
import sys
import time

import torch
from torch import nn


def conv_bn(cin, cout, k, stride=1):
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False),
        nn.BatchNorm2d(cout),
    )


class Bottleneck(nn.Module):
    def __init__(self, cin, width, cout, stride):
        super().__init__()
        self.reduce = conv_bn(cin, width, 1, stride)
        self.conv = conv_bn(width, width, 3)
        self.expand = conv_bn(width, cout, 1)
        self.projection = conv_bn(cin, cout, 1, stride) if (cin != cout or stride != 1) else None

    def forward(self, x):
        s = self.projection(x) if self.projection is not None else x
        y = torch.relu(self.reduce(x))
        y = torch.relu(self.conv(y))
        return torch.relu(self.expand(y) + s)


class ResNet51(nn.Module):
    def __init__(self, h=368, w=640, layout=(3, 4, 6, 3), widths=(16, 24, 32, 48),
                 channels=(64, 96, 128, 64), stem=64, hidden=100, outputs=12):
        super().__init__()
        self.stem = conv_bn(1, stem, 7, 2)
        self.pool = nn.MaxPool2d(3, 2, padding=1)
        blocks, c = [], stem
        for stage, (n, wd, out) in enumerate(zip(layout, widths, channels)):
            for b in range(n):
                blocks.append(Bottleneck(c, wd, out, 2 if stage > 0 and b == 0 else 1))
                c = out
        self.blocks = nn.Sequential(*blocks)
        self.avg = nn.AvgPool2d(7, stride=1)
        with torch.no_grad():
            n_in = self._features(torch.zeros(1, 1, h, w)).shape[1]
        self.fc1 = nn.Linear(n_in, hidden)
        self.fc2 = nn.Linear(hidden, outputs)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")

    def _features(self, x):
        x = self.pool(torch.relu(self.stem(x)))
        return torch.flatten(self.avg(self.blocks(x)), 1)

    def forward(self, x):
        return self.fc2(torch.relu(self.fc1(self._features(x))))


def load_exported(net, path):
    """Copies deepfly's exported tensors into `net`: `X.conv.weight` -> `X.0.weight`,
    `X.bn.{gamma,beta,running_mean,running_var}` -> `X.1.{weight,bias,running_*}`, and the
    Linear weights transposed (Burn stores them [in, out])."""
    from safetensors.numpy import load_file

    tensors = load_file(path)
    state = net.state_dict()
    renamed = {}
    for name, value in tensors.items():
        t = torch.from_numpy(value.copy())
        key = (name.replace(".conv.weight", ".0.weight")
               .replace(".bn.gamma", ".1.weight").replace(".bn.beta", ".1.bias")
               .replace(".bn.running_mean", ".1.running_mean")
               .replace(".bn.running_var", ".1.running_var"))
        if key.startswith("fc") and key.endswith(".weight"):
            t = t.t().contiguous()
        if key not in state:
            raise SystemExit(f"{path}: tensor {name} has no place in the PyTorch network")
        if tuple(state[key].shape) != tuple(t.shape):
            raise SystemExit(f"{path}: {name} is {tuple(t.shape)}, PyTorch wants {tuple(state[key].shape)}")
        renamed[key] = t
    missing = [k for k in state if k not in renamed and not k.endswith("num_batches_tracked")]
    if missing:
        raise SystemExit(f"{path}: no tensor for {missing[:3]}")
    net.load_state_dict(renamed, strict=False)


def main():
    forwards, steps = int(sys.argv[1]), int(sys.argv[2])
    threads = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    device = torch.device(os.environ.get("BENCH_TORCH_DEVICE", "cpu"))
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    if device.type == "cuda":
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cuda.matmul.allow_tf32 = False

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    net = ResNet51()
    params = sum(p.numel() for p in net.parameters() if p.requires_grad)
    outputs = None
    x1 = torch.rand(1, 1, 368, 640)
    if len(sys.argv) > 5:
        import numpy as np

        load_exported(net, sys.argv[4])
        x1 = torch.from_numpy(np.fromfile(sys.argv[5], dtype="<f4").reshape(1, 1, 368, 640))
    net, x1 = net.to(device), x1.to(device)

    net.eval()
    fwd = []
    with torch.no_grad():
        if len(sys.argv) > 5:
            outputs = net(x1)[0].tolist()
        net(x1)
        sync()
        for _ in range(forwards):
            t0 = time.perf_counter()
            net(x1)
            sync()
            fwd.append((time.perf_counter() - t0) * 1e3)

    net.train()
    opt = torch.optim.SGD(net.parameters(), lr=1e-6, momentum=0.9, weight_decay=1e-4)
    x6, t6 = torch.rand(6, 1, 368, 640, device=device), torch.rand(6, 12, device=device)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = ((net(x6) - t6) ** 2).sum() / (2 * 6)
        loss.backward()
        opt.step()
        sync()

    step()
    st = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        st.append((time.perf_counter() - t0) * 1e3)
    print(json.dumps({
        "torch": torch.__version__, "threads": threads, "device": str(device),
        "parameters": params, "forward_ms": fwd, "step_ms": st, "outputs": outputs,
    }))


if __name__ == "__main__":
    main()
