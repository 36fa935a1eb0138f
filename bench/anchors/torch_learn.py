#!/usr/bin/env python3
"""PyTorch anchor for `dexdeform bench learn`: one training step (forward, backward, Adam) of each
learning model at the small default sizes and batches, on one CPU thread, with the same shapes as
the Rust benchmark (perception: ConvONet encoder + occupancy decoder; scene VAE; skill model with
the MLP and the LSTM encoder). Prints one JSON object per case, like `dexdeform bench learn --json`.

    /work/venv-geomloss/bin/python bench/anchors/torch_learn.py [--steps 5]
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

torch.set_num_threads(1)
torch.manual_seed(0)


class ResnetBlockFC(nn.Module):
    def __init__(self, size_in, size_out):
        super().__init__()
        h = min(size_in, size_out)
        self.fc_0 = nn.Linear(size_in, h)
        self.fc_1 = nn.Linear(h, size_out)
        nn.init.zeros_(self.fc_1.weight)
        self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out, bias=False)

    def forward(self, x):
        dx = self.fc_1(F.relu(self.fc_0(F.relu(x))))
        return (x if self.shortcut is None else self.shortcut(x)) + dx


def conv3(i, o):
    return nn.Conv2d(i, o, 3, padding=1)


class UNet(nn.Module):
    def __init__(self, channels, depth, start):
        super().__init__()
        self.down = nn.ModuleList()
        outs = channels
        for i in range(depth):
            ins, outs = outs, start << i
            self.down.append(nn.ModuleList([conv3(ins, outs), conv3(outs, outs)]))
        self.up = nn.ModuleList()
        for _ in range(depth - 1):
            ins, outs = outs, outs // 2
            self.up.append(nn.ModuleList([nn.ConvTranspose2d(ins, outs, 2, stride=2),
                                          conv3(2 * outs, outs), conv3(outs, outs)]))
        self.last = nn.Conv2d(outs, channels, 1)

    def forward(self, x):
        skips = []
        for i, (c1, c2) in enumerate(self.down):
            x = F.relu(c2(F.relu(c1(x))))
            if i + 1 < len(self.down):
                skips.append(x)
                x = F.max_pool2d(x, 2)
        for up, c1, c2 in self.up:
            x = torch.cat([up(x), skips.pop()], 1)
            x = F.relu(c2(F.relu(c1(x))))
        return self.last(x)


PLANES = [(0, 2), (0, 1), (1, 2)]  # xz, xy, yz


def normalize(x, padding=0.1):
    return ((x - 0.5) / (1 + padding + 1e-5) + 0.5).clamp(0, 1 - 1e-5)


def plane_index(p, reso):
    """[B, 3, N] flat cell index per plane (nearest-lower cell)."""
    idx = []
    for a0, a1 in PLANES:
        col = (normalize(p[..., a0]) * reso).long().clamp(max=reso - 1)
        row = (normalize(p[..., a1]) * reso).long().clamp(max=reso - 1)
        idx.append(row * reso + col)
    return torch.stack(idx, 1)


class Encoder(nn.Module):
    def __init__(self, hidden=32, c_dim=16, blocks=5, reso=32, depth=3, filters=16):
        super().__init__()
        self.reso, self.c_dim = reso, c_dim
        self.fc_pos = nn.Linear(4, 2 * hidden)
        self.blocks = nn.ModuleList([ResnetBlockFC(2 * hidden, hidden) for _ in range(blocks)])
        self.fc_c = nn.Linear(hidden, c_dim)
        self.unet = UNet(c_dim, depth, filters)

    def pool_local(self, idx, net):
        b, n, c = net.shape
        r2 = self.reso * self.reso
        out = 0
        for k in range(3):
            i = idx[:, k].unsqueeze(-1).expand(b, n, c)
            m = torch.full((b, r2, c), float("-inf")).scatter_reduce(1, i, net, "amax", include_self=True)
            out = out + m.gather(1, i)
        return out

    def forward(self, p, labels):
        b, n, _ = p.shape
        idx = plane_index(p, self.reso)
        net = self.fc_pos(torch.cat([p - 0.5, labels.unsqueeze(-1)], -1))
        for i, block in enumerate(self.blocks):
            if i > 0:
                net = torch.cat([net, self.pool_local(idx, net)], 2)
            net = block(net)
        c = self.fc_c(net)
        r2 = self.reso * self.reso
        planes = []
        for k in range(3):
            i = idx[:, k].unsqueeze(-1).expand(b, n, self.c_dim)
            s = torch.zeros(b, r2, self.c_dim).scatter_reduce(1, i, c, "mean", include_self=False)
            planes.append(s.permute(0, 2, 1).reshape(b, self.c_dim, self.reso, self.reso))
        planes = torch.stack(planes, 1).reshape(b * 3, self.c_dim, self.reso, self.reso)
        return self.unet(planes).reshape(b, 3, self.c_dim, self.reso, self.reso)


class Decoder(nn.Module):
    def __init__(self, c_dim=16, hidden=32, blocks=5):
        super().__init__()
        self.fc_p = nn.Linear(3, hidden)
        self.fc_c = nn.ModuleList([nn.Linear(c_dim, hidden) for _ in range(blocks)])
        self.blocks = nn.ModuleList([ResnetBlockFC(hidden, hidden) for _ in range(blocks)])
        self.fc_out = nn.Linear(hidden, 3)

    def forward(self, q, planes):
        c = 0
        for k, (a0, a1) in enumerate(PLANES):
            g = torch.stack([normalize(q[..., a0]), normalize(q[..., a1])], -1) * 2 - 1
            s = F.grid_sample(planes[:, k], g.unsqueeze(1), padding_mode="border", align_corners=True)
            c = c + s.squeeze(2).transpose(1, 2)
        net = self.fc_p(q - 0.5)
        for fc_c, block in zip(self.fc_c, self.blocks):
            net = block(net + fc_c(c))
        return self.fc_out(F.relu(net))


class Vae(nn.Module):
    def __init__(self, c_dim=16, reso=32, channels=(32, 32, 64, 128), z=128):
        super().__init__()
        self.c_dim, self.reso, self.s = c_dim, reso, reso >> len(channels)
        ins, enc = c_dim, []
        for h in channels:
            enc.append(nn.Conv2d(ins, h, 3, stride=2, padding=1))
            ins = h
        self.enc = nn.ModuleList(enc)
        self.last = channels[-1]
        flat = self.last * self.s * self.s
        self.fc_mu, self.fc_logvar, self.fc_dec = nn.Linear(flat, z), nn.Linear(flat, z), nn.Linear(z, flat)
        rev = list(reversed(channels))
        up = lambda i, o: nn.ConvTranspose2d(i, o, 3, stride=2, padding=1, output_padding=1)
        self.dec = nn.ModuleList([up(rev[i], rev[i + 1]) for i in range(len(rev) - 1)])
        self.final_up = up(channels[0], channels[0])
        self.final_conv = nn.Conv2d(channels[0], 3 * c_dim, 3, padding=1)

    def forward(self, planes):
        b = planes.shape[0]
        h = planes.reshape(b * 3, self.c_dim, self.reso, self.reso)
        for conv in self.enc:
            h = F.leaky_relu(conv(h), 0.01)
        h = h.reshape(b, 3, -1).sum(1)
        mu, logvar = self.fc_mu(h), self.fc_logvar(h)
        zz = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
        h = self.fc_dec(zz).reshape(b, self.last, self.s, self.s)
        for up in self.dec:
            h = F.leaky_relu(up(h), 0.01)
        h = self.final_conv(F.leaky_relu(self.final_up(h), 0.01))
        out = h.reshape(b, 3, self.c_dim, self.reso, self.reso)
        mse = (out - planes).pow(2).sum() / (b * 3 * self.c_dim)
        kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum() / b
        return mse + 1e-4 * kl


def mlp(sizes):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i + 2 < len(sizes):
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Skill(nn.Module):
    """SkillConfig::small: latent 64, K 10, N 5, step MLP (128, 32), head 128, T/π (256, 128)."""

    def __init__(self, kind, a=26, s=128, z=64, k=10):
        super().__init__()
        self.kind, self.k = kind, k
        if kind == "lstm":
            self.lstm = nn.LSTM(a + s, 64, num_layers=2, batch_first=True)
            flat = 64 * k
        else:
            self.act = mlp([a, 128, 128, 32])
            self.state = mlp([s, 128, 128, 32])
            flat = 2 * 32 * k
        self.head = mlp([flat, 128, 128])
        self.fc_mu, self.fc_logvar = nn.Linear(128, z), nn.Linear(128, z)
        self.dyn = mlp([s + z, 256, 128, s])
        self.dec = mlp([s + z, 256, 128, a])

    def encode(self, a, s):
        b = a.shape[0]
        if self.kind == "lstm":
            h = self.lstm(torch.cat([a, s], 2))[0].reshape(b, -1)
        else:
            h = torch.cat([self.act(a).reshape(b, -1), self.state(s).reshape(b, -1)], 1)
        h = self.head(h)
        return self.fc_mu(h), self.fc_logvar(h)

    def forward(self, actions, states):
        b, nk, _ = actions.shape
        k, n = self.k, nk // self.k
        acts, kls, dyns = 0, 0, 0
        s = states[:, 0]
        for i in range(n):
            a, st = actions[:, i * k:(i + 1) * k], states[:, i * k:(i + 1) * k]
            mu, logvar = self.encode(a, st)
            z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)
            zz = z.unsqueeze(1).expand(b, k, z.shape[1])
            acts = acts + (self.dec(torch.cat([st, zz], 2)) - a).pow(2).sum()
            kls = kls - 0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum()
            s = self.dyn(torch.cat([s, z], 1))
            dyns = dyns + (s - states[:, (i + 1) * k]).pow(2).sum()
        return acts / (b * n * k) + 1e-4 * kls / (b * n) + dyns / (b * n * states.shape[2])


def timed(steps, f):
    f()
    v = []
    for _ in range(max(steps, 1)):
        t = time.perf_counter()
        f()
        v.append((time.perf_counter() - t) * 1e3)
    v.sort()
    return v[len(v) // 2], v[0]


def step_fn(params, loss_fn):
    opt = torch.optim.Adam(params, lr=1e-3)

    def f():
        opt.zero_grad()
        loss_fn().backward()
        opt.step()

    return f


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    out = []
    bs, npts, nq = 8, 640, 1024
    p = torch.rand(bs, npts, 3) * 0.5 + 0.25
    labels = torch.cat([torch.zeros(bs, 512), torch.ones(bs, 128)], 1)
    q = torch.rand(bs, nq, 3)
    y = torch.randint(0, 3, (bs * nq,))
    enc, dec = Encoder(), Decoder()
    f = step_fn(list(enc.parameters()) + list(dec.parameters()),
                lambda: F.cross_entropy(dec(q, enc(p, labels)).reshape(-1, 3), y))
    out.append(("perception", bs, timed(args.steps, f)))
    with torch.no_grad():
        planes = enc(p, labels)
    vae = Vae()
    out.append(("vae", bs, timed(args.steps, step_fn(vae.parameters(), lambda: vae(planes)))))
    b = 16
    acts, sts = torch.randn(b, 50, 26), torch.randn(b, 51, 128)
    for kind in ["mlp", "lstm"]:
        m = Skill(kind)
        out.append((f"skill-{kind}", b, timed(args.steps, step_fn(m.parameters(), lambda: m(acts, sts)))))
    for case, batch, (med, mn) in out:
        print(json.dumps({"bench": "learn-torch", "case": case, "batch": batch, "threads": 1,
                          "torch": torch.__version__, "ms_per_step_median": med, "ms_per_step_min": mn}))


if __name__ == "__main__":
    main()
