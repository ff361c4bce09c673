"""Fit a cone to segmentation masks from three calibrated views, with no initial guess.

    python examples/fit_multiview_masks.py [--views 3] [--flip 0.02] [--overlay masks.png]

Renders the masks of a 0.4 m cone from cameras placed around it about 1.2 m away (640x480,
f = 500), optionally flips a fraction of the pixels at random (segmentation noise), fits with
`conefit.fit_masks`, prints each field beside the truth with its error bar, and writes the
fitted silhouettes over the masks side by side. Then shows what one view alone can and cannot
do: with nothing known the scale along the camera ray is reported unidentified; with the height
known (and a rough start) the rest is recovered.
"""

import argparse
import math

import cv2
import jax.numpy as jnp
import numpy as np

import conefit


def cameras_around(target, n, distance=1.2, width=640, height=480, f=500.0):
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n
        eye = np.asarray(target) + distance * np.array([0.9 * math.cos(a), 0.9 * math.sin(a), 0.45])
        cams.append(
            conefit.Camera.look_at(
                eye=eye,
                target=target,
                up=[0, 0, 1],
                fx=f,
                fy=f,
                cx=(width - 1) / 2,
                cy=(height - 1) / 2,
                width=width,
                height=height,
            )
        )
    return cams


def report(result, truth):
    steps, rms = int(result.steps), float(result.rms)
    print(f"  {result.message}; {steps} solver steps, edge rms {rms:.3f} px")
    for name in ("base", "axis", "height", "radius"):
        fit = np.atleast_1d(np.asarray(getattr(result.cone, name)))
        std = np.atleast_1d(np.asarray(getattr(result.std, name)))
        true = np.atleast_1d(
            np.asarray(truth.direction if name == "axis" else getattr(truth, name))
        )
        cells = "  ".join(f"{v:+.5f}±{s:.5f} (true {t:+.5f})" for v, s, t in zip(fit, std, true))
        print(f"  {name:>7}: {cells}")
    err = np.linalg.norm(np.asarray(result.cone.apex) - np.asarray(truth.apex))
    print(f"  apex error {err * 1e3:.3f} mm")


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--views", type=int, default=3, help="number of cameras around the cone (>= 2)"
    )
    parser.add_argument(
        "--flip", type=float, default=0.0, help="fraction of pixels flipped at random"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overlay", default="fit_multiview_masks.png", help="overlay PNG to write")
    args = parser.parse_args()

    truth = conefit.Cone(base=[0.02, -0.01, 0.0], axis=[0.1, 0.05, 1.0], height=0.4, radius=0.15)
    cams = cameras_around([0.0, 0.0, 0.15], args.views)
    rng = np.random.default_rng(args.seed)
    masks = [np.asarray(conefit.render_mask(truth, c)) for c in cams]
    masks = [m ^ (rng.random(m.shape) < args.flip) for m in masks]

    print(f"{args.views} views, {args.flip:.0%} of pixels flipped, no initial guess:")
    result = conefit.fit_masks(masks, cams, dtype=jnp.float32)
    report(result, truth)

    # Overlay: each mask in grey, the fitted silhouette's outline in green.
    tiles = []
    for m, cam in zip(masks, cams):
        img = cv2.cvtColor((m * 160).astype(np.uint8), cv2.COLOR_GRAY2BGR)
        fitted = np.asarray(conefit.render_mask(result.cone, cam)).astype(np.uint8)
        contours, _ = cv2.findContours(fitted, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (0, 255, 0), 1)
        tiles.append(img)
    cv2.imwrite(args.overlay, np.concatenate(tiles, axis=1))
    print(f"overlay: {args.overlay}")

    # One view: a start 2 cm and 5 degrees off.
    u = np.asarray(truth.direction)
    perp = np.cross(u, [1.0, 0, 0])
    perp /= np.linalg.norm(perp)
    tilted = math.cos(math.radians(5)) * u + math.sin(math.radians(5)) * perp
    init = conefit.Cone(np.asarray(truth.base) + [0.02, 0, 0], tilted, 0.4, 0.17)
    print("one view, nothing known:")
    report(conefit.fit_masks(masks[:1], cams[:1], init=init, dtype=jnp.float32), truth)
    print("one view, height known:")
    report(
        conefit.fit_masks(masks[:1], cams[:1], init=init, fixed=("height",), dtype=jnp.float32),
        truth,
    )


if __name__ == "__main__":
    main()
