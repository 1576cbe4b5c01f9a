"""Why the TS-Head did not refine the size, and what the size gain changes (docs/experiments/size_gain.md).

The encoder of a trained network is frozen; its pooled features and ``s_init`` are cached for a few
thousand training objects whose initial sizes are off by 5-20 %. Then copies of the trained
TS-Head are fine-tuned on the cache alone (Adam, batch 16, the paper's L1 size loss), with
``s_init`` fed in metres (the paper) or with a gain (``TSHead.set_size_gain``), and scored on a
validation split: the mean relative size error before and after. A ridge regression of
``log(s_gt / s_init)`` on the same features bounds what a linear read-out can get.

    python scripts/size_probe.py --train data/synth/train_heldout6 --val data/synth/val
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from catre.data.dataset import InitNoise, NocsFrames, ObjectSampleDataset, collate
from catre.model.catre import Pose, focalize
from catre.model.pretrained import load_weights

NOISE = InitNoise(rot_std_deg=(10.0, 5.0, 2.5), trans_std=(0.01, 0.005), size_std=(0.0,),
                  size_rel_std=(0.2, 0.1, 0.05))  # fmt: skip


def cache(net, root: str, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(features (n, 1088), s_init (n, 3), s_gt (n, 3))`` of ``n`` random objects of ``root``."""
    cfg = net.config
    ds = ObjectSampleDataset(NocsFrames(root), n_obs=cfg.n_obs, n_prior=cfg.n_prior, prior="bundled",
                             seed=seed, init_noise=NOISE)  # fmt: skip
    idx = np.random.default_rng(seed).permutation(len(ds))[:n]
    feats, s0, s = [], [], []
    with torch.no_grad():
        for b in DataLoader(Subset(ds, idx), batch_size=64, collate_fn=collate, num_workers=1):
            pose = Pose(b["R_init"], b["t_init"], b["size_init"])
            (point_o, glob_o), _ = net.encode(*focalize(b["points"], b["prior"], pose))
            feats.append(torch.cat([glob_o, point_o.amax(1)], 1))
            s0.append(b["size_init"])
            s.append(b["size"])
    return torch.cat(feats), torch.cat(s0), torch.cat(s)


def rel_err(s: torch.Tensor, s_gt: torch.Tensor) -> float:
    return 100 * float(((s - s_gt).abs() / s_gt).mean())


def ridge(tr, va, lam: float) -> torch.Tensor:
    (f_tr, s0_tr, s_tr), (f_va, s0_va, _) = tr, va
    x_tr = torch.cat([f_tr, torch.log(s0_tr)], 1).double()
    x_va = torch.cat([f_va, torch.log(s0_va)], 1).double()
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a = torch.cat([(x_tr - mu) / sd, torch.ones(len(x_tr), 1, dtype=torch.double)], 1)
    b = torch.cat([(x_va - mu) / sd, torch.ones(len(x_va), 1, dtype=torch.double)], 1)
    w = torch.linalg.solve(a.T @ a + lam * torch.eye(a.shape[1], dtype=torch.double),
                           a.T @ torch.log(s_tr / s0_tr).double())  # fmt: skip
    return s0_va * torch.exp((b @ w).float())


def fine_tune(head, tr, va, gain: float, lr: float, steps: int, seed: int = 0) -> torch.Tensor:
    head = copy.deepcopy(head)
    head.set_size_gain(gain)
    f_tr, s0_tr, s_tr = tr
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(0, len(f_tr), (16,), generator=g)
        s = s0_tr[i] + head(torch.cat([f_tr[i], s0_tr[i]], 1))[1]
        loss = (s - s_tr[i]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    f_va, s0_va, _ = va
    with torch.no_grad():
        return s0_va + head(torch.cat([f_va, s0_va], 1))[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", default="data/synth/train_heldout6", help="training split (NOCS layout)")
    ap.add_argument("--val", default="data/synth/val", help="validation split")
    ap.add_argument("--ckpt", default=None, help="a catre checkpoint (default: the shipped weights)")
    ap.add_argument("--objects", type=int, default=4000, help="cached training objects (default 4000)")
    ap.add_argument("--steps", type=int, default=3000, help="fine-tuning steps per variant (default 3000)")
    ap.add_argument("--gains", type=float, nargs="+", default=[1.0, 10.0, 30.0])
    ap.add_argument("--lr", type=float, default=1e-4)
    args = ap.parse_args()
    torch.manual_seed(0)
    net = load_weights(ckpt=args.ckpt)[0].eval()
    t0 = time.time()
    tr = cache(net, args.train, args.objects, 1)
    va = cache(net, args.val, 256, 2)
    print(f"cached {len(tr[0])} training and {len(va[0])} validation objects in {time.time() - t0:.0f} s")
    _, s0_va, s_va = va
    with torch.no_grad():
        as_is = s0_va + net.ts_head(torch.cat([va[0], s0_va], 1))[1]
    print("| TS-Head | mean relative size error, validation (%) |\n|---|---|")
    print(f"| init | {rel_err(s0_va, s_va):.2f} |")
    print(f"| the network's own head, unchanged | {rel_err(as_is, s_va):.2f} |")
    for lam in (10.0, 100.0):
        err = rel_err(ridge(tr, va, lam), s_va)
        print(f"| ridge regression on the same features (lambda {lam:g}) | {err:.2f} |")
    for gain in args.gains:
        s = fine_tune(net.ts_head, tr, va, gain, args.lr, args.steps)
        label = "s_init in metres (the paper)" if gain == 1 else f"size gain {gain:g}"
        print(f"| head fine-tuned {args.steps} steps, lr {args.lr:g}, {label} | {rel_err(s, s_va):.2f} |")


if __name__ == "__main__":
    main()
