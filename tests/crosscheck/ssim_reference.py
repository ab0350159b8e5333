"""Writes the SSIM/PSNR fixture: a few seeded 8-bit RGB image pairs (PNG) and what
scikit-image computes on them, in both settings, into tests/fixtures/ssim/.
The Rust test (tests/metrics.rs) reads the PNGs and must reproduce these numbers; it does not
need scikit-image. Regenerate with `make ssim-fixtures` (needs scikit-image in .venv).

Pairs: a smooth gradient image against noisy, blurred, shifted and contrast-changed versions,
plus an unrelated random pair; one size is not square to catch axis mix-ups.
"""
import json
from pathlib import Path

import numpy as np
import skimage
from PIL import Image
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

OUT = Path(__file__).resolve().parent.parent / "fixtures" / "ssim"


def smooth(h, w, rng):
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    img = np.stack([0.5 + 0.4 * np.sin(6 * x + 2 * y), 0.5 + 0.4 * np.cos(5 * y - x), x * y], -1)
    img += 0.05 * rng.standard_normal(img.shape)
    return np.clip(img, 0, 1)


def to8(img):
    return np.round(np.clip(img, 0, 1) * 255).astype(np.uint8)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(2024)
    cases = {}
    for name, (h, w) in {"square": (64, 64), "wide": (48, 80)}.items():
        ref = smooth(h, w, rng)
        variants = {
            "noise": ref + 0.08 * rng.standard_normal(ref.shape),
            "blur": (ref + np.roll(ref, 1, 0) + np.roll(ref, 1, 1) + np.roll(ref, -1, 0)) / 4,
            "shift": np.roll(ref, 2, 1),
            "contrast": 0.3 + 0.5 * ref,
            "random": rng.random(ref.shape),
        }
        Image.fromarray(to8(ref)).save(OUT / f"{name}_ref.png")
        a = to8(ref).astype(np.float64) / 255
        for v, img in variants.items():
            Image.fromarray(to8(img)).save(OUT / f"{name}_{v}.png")
            b = to8(img).astype(np.float64) / 255
            cases[f"{name}_{v}"] = {
                "a": f"{name}_ref.png",
                "b": f"{name}_{v}.png",
                "ssim_uniform7": structural_similarity(a, b, data_range=1.0, channel_axis=-1),
                "ssim_gaussian11": structural_similarity(a, b, data_range=1.0, channel_axis=-1, gaussian_weights=True,
                                                         sigma=1.5, use_sample_covariance=False),
                "psnr": peak_signal_noise_ratio(a, b, data_range=1.0),
            }
    meta = {"scikit_image": skimage.__version__, "numpy": np.__version__, "cases": cases}
    (OUT / "expected.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(json.dumps({k: round(v["ssim_uniform7"], 6) for k, v in cases.items()}))


if __name__ == "__main__":
    main()
