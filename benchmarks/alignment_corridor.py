"""The corridor experiment of docs/alignment.md (issue 20, item 2; not solved): align_pose on a
ray-cast corridor textured with scikit-image images, exact depth, from rough starts.

Run: ``python benchmarks/alignment_corridor.py`` (all start/hypothesis rows) or with any argument
(the default and the five-hypothesis rows only).
"""

# ruff: noqa
import math, sys, torch
import torch.nn.functional as F
import numpy as np
from skimage import data as skdata
from skimage.transform import resize
from skimage.filters import gaussian

torch.set_num_threads(1)
from dyna_geom.alignment import align_pose
from dyna_geom.geometry import pose_from_axis_angle

LO, HI = (-1.6, -1.3, -1.0), (1.6, 1.2, 40.0)


def textures():
    out = []
    for img in (skdata.brick(), skdata.gravel(), skdata.grass()):
        t = resize(img.astype(np.float64) / 255.0, (128, 128), anti_aliasing=True)
        t = gaussian(t, 1.0, mode="wrap")
        t = 0.15 + 0.7 * (t - t.min()) / (t.max() - t.min())
        out.append(torch.from_numpy(t))
    return out


TEX = textures()


def lookup(tex, s, t, metres=3.0):
    n = tex.shape[0]
    x, y = s / metres * n, t / metres * n
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.long() % n, y0.long() % n
    x1, y1 = (x0 + 1) % n, (y0 + 1) % n
    return (
        tex[y0, x0] * (1 - fx) * (1 - fy)
        + tex[y0, x1] * fx * (1 - fy)
        + tex[y1, x0] * (1 - fx) * fy
        + tex[y1, x1] * fx * fy
    )


def render(cam_T_tgt, K, H, W):
    B = cam_T_tgt.shape[0]
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    rays = torch.linalg.inv(K[0]) @ torch.stack((u, v, torch.ones_like(u))).reshape(3, -1)
    R, t = cam_T_tgt[:, :3, :3], cam_T_tgt[:, :3, 3:]
    origin = -R.transpose(1, 2) @ t
    d = R.transpose(1, 2) @ rays
    lo = torch.tensor(LO, dtype=torch.float64).view(1, 3, 1)
    hi = torch.tensor(HI, dtype=torch.float64).view(1, 3, 1)
    t1, t2 = (lo - origin) / d, (hi - origin) / d
    lam = torch.maximum(t1, t2).amin(1)  # (B, N) exit of the box: the wall seen from inside
    face = torch.maximum(t1, t2).argmin(1)  # 0: side walls, 1: floor/ceiling, 2: back wall
    X = origin + d * lam[:, None]
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    walls = lookup(TEX[0], z, y + 5 * (x > 0))
    floors = lookup(TEX[1], x, z)
    back = lookup(TEX[2], x, y)
    img = torch.where(face == 0, walls, torch.where(face == 1, floors, back))
    return img.reshape(B, 1, H, W), lam.reshape(B, 1, H, W)


def scene(true, H=64, W=224):
    f = 0.55 * W
    K = torch.tensor(
        [[[f, 0.0, (W - 1) / 2 + 0.3], [0.0, f, (H - 1) / 2 - 0.2], [0.0, 0.0, 1.0]]],
        dtype=torch.float64,
    )
    B = true.shape[0]
    it, dt = render(torch.eye(4, dtype=torch.float64).expand(B, 4, 4), K, H, W)
    is_, _ = render(true, K, H, W)
    return it, is_, dt, K.expand(B, 3, 3)


def rot_deg(a, b):
    Rr = a[:, :3, :3] @ b[:, :3, :3].transpose(1, 2)
    c = ((Rr.diagonal(dim1=1, dim2=2).sum(1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(c))


speeds = (0.4, 0.8, 1.4)
turns = [(0.0, 0.3, 0.0), (0.2, -0.5, 0.0), (-0.3, 0.8, 0.1)]
rv = torch.tensor([[math.radians(a) for a in tr] for tr in turns], dtype=torch.float64)
tt = torch.tensor([[0.02, -0.01, s] for s in speeds], dtype=torch.float64)
true = pose_from_axis_angle(rv, tt)
it, is_, dt, K = scene(true)
print("depth range", dt.min().item(), dt.max().item(), "img std", it.std().item())
for f in (0.5, 0.6, 1.5):
    init = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    init[:, :3, 3] = f * true[:, :3, 3]
    for hyp in [None, (0.5, 1, 2)] if len(sys.argv) < 2 else ["default"]:
        kw = {} if hyp == "default" else {"translation_hypotheses": hyp}
        pose, info = align_pose(it.float(), is_.float(), dt.float(), K.float(), init.float(), **kw)
        te = (pose[:, :3, 3].double() - true[:, :3, 3]).norm(dim=1) / true[:, :3, 3].norm(dim=1)
        print(
            f,
            hyp,
            "rot",
            rot_deg(pose.double(), true).numpy().round(4),
            "t%",
            (100 * te).numpy().round(2),
            info.converged.tolist(),
            info.iterations.tolist(),
        )
print("---")
for f in (0.5, 1.5):
    init = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    init[:, :3, 3] = f * true[:, :3, 3]
    for kw in (
        {"translation_hypotheses": (0.5, 0.7, 1, 1.4, 2)},
        {"translation_hypotheses": (0.5, 0.7, 1, 1.4, 2), "levels": 4},
        {"translation_hypotheses": (0.5, 0.7, 1, 1.4, 2), "iterations": (20, 20, 20)},
    ):
        pose, info = align_pose(it.float(), is_.float(), dt.float(), K.float(), init.float(), **kw)
        te = (pose[:, :3, 3].double() - true[:, :3, 3]).norm(dim=1) / true[:, :3, 3].norm(dim=1)
        print(
            f,
            kw,
            "rot",
            rot_deg(pose.double(), true).numpy().round(4),
            "t%",
            (100 * te).numpy().round(2),
            info.converged.tolist(),
            (info.cost / info.initial_cost).numpy().round(3),
        )
