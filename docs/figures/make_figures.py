"""Write the figures of the documentation (plain SVG, no plotting library needed).

Run from the repository root: ``python docs/figures/make_figures.py``. The output,
``docs/figures/dataflow.svg``, is committed next to this script; rerun it after editing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape

OUT = Path(__file__).resolve().parent

COLOURS = {
    "input": ("#f4f4f4", "#777777"),
    "nn": ("#dce9f7", "#3b6ea8"),  # dyna_geom.nn (depth network)
    "motion": ("#fbe5cf", "#b86b1d"),  # dyna_geom.nn.MotionNet
    "geometry": ("#dff1dc", "#3f8a37"),  # dyna_geom.geometry / warping
    "loss": ("#ececec", "#555555"),  # dyna_geom.losses
}


@dataclass
class Box:
    x: float
    y: float
    w: float
    h: float
    title: str
    sub: str
    kind: str

    @property
    def cx(self) -> float:
        return self.x + self.w / 2

    @property
    def bottom(self) -> float:
        return self.y + self.h

    @property
    def right(self) -> float:
        return self.x + self.w


def _box(b: Box) -> str:
    fill, stroke = COLOURS[b.kind]
    lines = [
        f'<rect x="{b.x}" y="{b.y}" width="{b.w}" height="{b.h}" rx="6" fill="{fill}" '
        f'stroke="{stroke}" stroke-width="1.5"/>',
        f'<text x="{b.cx}" y="{b.y + 19}" class="t">{escape(b.title)}</text>',
    ]
    for i, part in enumerate(b.sub.split("\n")):
        lines.append(f'<text x="{b.cx}" y="{b.y + 36 + 14 * i}" class="s">{escape(part)}</text>')
    return "\n".join(lines)


def _path(
    points: list[tuple[float, float]], label: str = "", at: int = 0, dx: float = 6, dy: float = 4
) -> str:
    d = "M " + " L ".join(f"{x:.0f} {y:.0f}" for x, y in points)
    out = f'<path d="{d}" class="a" marker-end="url(#arrow)"/>'
    if label:
        (x0, y0), (x1, y1) = points[at], points[at + 1]
        out += (
            f'<text x="{(x0 + x1) / 2 + dx:.0f}" y="{(y0 + y1) / 2 + dy:.0f}" class="l">'
            f"{escape(label)}</text>"
        )
    return out


def dataflow_svg() -> str:
    """The data flow of one training step of Dyna-DepthFormer (``docs/architecture.md``)."""
    W, H = 920, 800
    L, LW = 50, 400  # left lane: depth network
    R, RW = 500, 380  # right lane: pose and motion
    inp = Box(
        W / 2 - 240,
        16,
        480,
        46,
        "frames I_t, I_s (s in {t-1, t+1}), K",
        "images (B,3,H,W), K (B,3,3) in pixels",
        "input",
    )
    enc = Box(
        L,
        100,
        LW,
        56,
        "ResNetEncoder (every frame)",
        "multi-scale features F_t^k, F_s^k (strides 2..32)",
        "nn",
    )
    coarse = Box(L, 186, LW, 56, "CoarseDepthHead(F_t)", "depth_coarse (one scale)", "nn")
    refs = Box(
        L,
        272,
        LW,
        56,
        "project_reference_points(depth_coarse, src_T_tgt, K_k)",
        "eq. (9): where each target pixel lands in I_s",
        "geometry",
    )
    tca = Box(
        L,
        358,
        LW,
        56,
        "TemporalCrossAttention(F_t, [F_s], ...)",
        "deformable, M heads x P points around the references -> F_t'",
        "nn",
    )
    dsa = Box(
        L,
        444,
        LW,
        56,
        "DeformableSelfAttention(F_t')",
        "eq. (11): around each query's own pixel -> F_t''",
        "nn",
    )
    dec = Box(
        L,
        530,
        LW,
        56,
        "HRDepthDecoder(F_t'', skips)",
        "sigmoid disparity at 4 scales -> depth_t",
        "nn",
    )
    pose = Box(
        R,
        100,
        RW,
        56,
        "MotionNet.pose(I_t, I_s)",
        "axis-angle + translation -> src_T_tgt (B,4,4)",
        "motion",
    )
    warp = Box(
        R,
        530,
        RW,
        56,
        "warp(I_s, depth_t, src_T_tgt, K, motion)",
        "I_s->t and valid; X_s = R X_t + t + T_res(p)",
        "geometry",
    )
    mot = Box(
        R,
        616,
        RW,
        56,
        "MotionNet.motion_field(I_t, I_s->t)",
        "dT;  T_res <- T_res + dT  (n = 6 times)",
        "motion",
    )
    loss = Box(
        L,
        712,
        R + RW - L,
        62,
        "loss = 1 min_reprojection(photometric_error, identity, valid)",
        "+ 0.01 motion_smoothness(T_res, depth_t) + 0.001 edge_aware_smoothness(disp, I_t)\n+ 0.01 group_sparsity(T_res)",
        "loss",
    )
    boxes = [inp, enc, coarse, refs, tca, dsa, dec, pose, warp, mot, loss]

    arrows = [
        _path([(enc.cx, inp.bottom), (enc.cx, enc.y)]),
        _path([(pose.cx, inp.bottom), (pose.cx, pose.y)]),
        _path([(enc.cx, enc.bottom), (enc.cx, coarse.y)], "F_t"),
        _path([(enc.cx, coarse.bottom), (enc.cx, refs.y)], "depth_coarse"),
        _path([(enc.cx, refs.bottom), (enc.cx, tca.y)], "reference points"),
        _path([(enc.cx, tca.bottom), (enc.cx, dsa.y)], "F_t'"),
        _path([(enc.cx, dsa.bottom), (enc.cx, dec.y)], "F_t''"),
        # F_s skips past the coarse head and the projection, along the left margin
        _path(
            [(L, enc.y + 40), (L - 22, enc.y + 40), (L - 22, tca.y + 28), (L, tca.y + 28)],
            "F_s",
            at=1,
            dx=-18,
        ),
        # the pose feeds the reference points (scaled K) and the warp
        _path(
            [(pose.x + 60, pose.bottom), (pose.x + 60, refs.y + 28), (refs.right, refs.y + 28)],
            "src_T_tgt",
            at=0,
        ),
        _path(
            [(pose.right - 30, pose.bottom), (pose.right - 30, warp.y)], "src_T_tgt", at=0, dx=-66
        ),
        _path([(dec.right, dec.y + 28), (warp.x, warp.y + 28)], "depth_t", dx=-22, dy=-10),
        _path([(warp.cx, warp.bottom), (warp.cx, mot.y)], "I_s->t"),
        # the refinement loop: T_res goes back into the warp
        _path(
            [
                (mot.right, mot.y + 28),
                (mot.right + 16, mot.y + 28),
                (mot.right + 16, warp.y + 28),
                (warp.right, warp.y + 28),
            ],
            "T_res (x n)",
            at=1,
            dx=-72,
        ),
        _path([(mot.cx, mot.bottom), (mot.cx, loss.y)], "T_res"),
        _path([(dec.cx, dec.bottom), (dec.cx, loss.y)], "disparity, depth_t"),
        _path(
            [(warp.x, warp.y + 44), (warp.x - 22, warp.y + 44), (warp.x - 22, loss.y)],
            "I_s->t, valid",
            at=1,
            dx=-80,
        ),
    ]
    legend = []
    for i, (kind, text) in enumerate(
        [
            ("nn", "dyna_geom.nn (depth network)"),
            ("motion", "dyna_geom.nn.MotionNet"),
            ("geometry", "dyna_geom.geometry / warping"),
            ("loss", "dyna_geom.losses"),
        ]
    ):
        fill, stroke = COLOURS[kind]
        x = 440
        y = 384 + 22 * i
        legend.append(
            f'<rect x="{x + 150}" y="{y}" width="14" height="14" fill="{fill}" stroke="{stroke}"/>'
            f'<text x="{x + 172}" y="{y + 11}" class="g">{escape(text)}</text>'
        )
    style = (
        "<style>"
        ".t{font:600 12.5px monospace;text-anchor:middle;fill:#111}"
        ".s{font:11px sans-serif;text-anchor:middle;fill:#333}"
        ".l{font:italic 11px sans-serif;fill:#444}"
        ".g{font:11px sans-serif;fill:#333}"
        ".a{fill:none;stroke:#444;stroke-width:1.4}"
        "</style>"
    )
    defs = (
        '<defs><marker id="arrow" viewBox="0 0 10 10" refX="9" refY="5" markerWidth="7" '
        'markerHeight="7" orient="auto-start-reverse"><path d="M 0 0 L 10 5 L 0 10 z" '
        'fill="#444"/></marker></defs>'
    )
    body = "\n".join([*map(_box, boxes), *arrows, *legend])
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" '
        f'viewBox="0 0 {W} {H}" role="img" aria-label="Dyna-DepthFormer data flow">\n'
        f'<rect width="{W}" height="{H}" fill="white"/>\n{style}\n{defs}\n{body}\n</svg>\n'
    )


def main() -> None:
    (OUT / "dataflow.svg").write_text(dataflow_svg(), encoding="utf-8")
    print(f"wrote {OUT / 'dataflow.svg'}")


if __name__ == "__main__":
    main()
