"""Render a cone's depth image, add sensor noise, fit the cone back, report, draw an overlay.

    python examples/fit_synthetic_depth.py [--noise 0.001] [--width 640] [--overlay fit.png]

The fit gets no initial guess. It prints each field beside the truth with its error bar
(one standard deviation from the Gauss-Newton covariance) and writes the fitted silhouette
and axis over a colour-mapped depth image.
"""

import argparse

import cv2
import jax.numpy as jnp
import numpy as np

import conefit


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--noise", type=float, default=1e-3, help="depth noise std, metres (default 1e-3)"
    )
    parser.add_argument(
        "--width", type=int, default=640, help="image width in pixels; height is 3/4 of it"
    )
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    parser.add_argument("--overlay", default="fit_synthetic_depth.png", help="overlay PNG to write")
    args = parser.parse_args()

    width, height = args.width, args.width * 3 // 4
    f = 500.0 * width / 640
    camera = conefit.Camera.look_at(
        eye=[0.7, -0.8, 0.55],
        target=[0.0, 0.0, 0.15],
        up=[0.0, 0.0, 1.0],
        fx=f,
        fy=f,
        cx=(width - 1) / 2,
        cy=(height - 1) / 2,
        width=width,
        height=height,
    )
    truth = conefit.Cone(base=[0.01, -0.02, 0.0], axis=[0.1, 0.05, 1.0], height=0.4, radius=0.15)
    depth = np.asarray(conefit.render_depth(truth, camera))
    rng = np.random.default_rng(args.seed)
    noisy = np.where(depth > 0, depth + args.noise * rng.normal(size=depth.shape), 0).astype(
        np.float32
    )

    result = conefit.fit_depth(noisy, camera)
    print(f"{width}x{height}, noise {args.noise * 1e3:g} mm, {int((noisy > 0).sum())} valid pixels")
    steps, rms = int(result.steps), float(result.rms)
    print(f"{result.message}; {steps} solver steps, depth rms {rms * 1e3:.3f} mm")
    for name in ("base", "axis", "height", "radius"):
        fit = np.atleast_1d(np.asarray(getattr(result.cone, name)))
        std = np.atleast_1d(np.asarray(getattr(result.std, name)))
        true = np.atleast_1d(
            np.asarray(truth.direction if name == "axis" else getattr(truth, name))
        )
        cells = "  ".join(f"{v:+.5f}±{s:.5f} (true {t:+.5f})" for v, s, t in zip(fit, std, true))
        print(f"{name:>7}: {cells}")
    print(f"apex error: {np.linalg.norm(np.asarray(result.cone.apex - truth.apex)) * 1e3:.3f} mm")

    # Overlay: colour-mapped depth, fitted silhouette in white, axis from base to apex.
    valid = noisy > 0
    lo, hi = noisy[valid].min(), noisy[valid].max()
    grey = np.where(valid, 255 * (noisy - lo) / max(hi - lo, 1e-9), 0).astype(np.uint8)
    image = cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)
    image[~valid] = 0
    mask = np.asarray(conefit.render_mask(result.cone, camera)).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, (255, 255, 255), 1)
    ends = np.asarray(camera.project(jnp.stack([result.cone.base, result.cone.apex])))
    cv2.line(
        image,
        tuple(np.round(ends[0]).astype(int)),
        tuple(np.round(ends[1]).astype(int)),
        (255, 255, 255),
        1,
    )
    cv2.imwrite(args.overlay, image)
    print(f"overlay -> {args.overlay}")


if __name__ == "__main__":
    main()
