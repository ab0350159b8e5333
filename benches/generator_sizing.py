"""Sizes of the car generator's parts (issue 24, docs/generator.md) by arithmetic, before any
timing: parameters and multiply-adds of SSDNeRF's ADM-style U-Net (DenoisingUnetMod) at the
paper's shapes and at the 2-core plan, the triplane decoder's parameters, the DDIM timestep lists
and the linear schedule's alpha-bar values that the tests pin. Standard library only; no timing
(that is `bench-generator`'s job once the model exists).

    python3 benches/generator_sizing.py          # a table
    python3 benches/generator_sizing.py --json   # the same as JSON

The layer walk follows SSDNeRF's lib/models/architecture/ddpm/denoising.py (b9d195d) and the
mmgen blocks it builds: ResBlock = GroupNorm, SiLU, conv3x3, GroupNorm with a time-embedding
projection (scale and shift: 2 x channels), SiLU, conv3x3, and a 1x1 shortcut when the width
changes; attention = GroupNorm, a 1x1 qkv projection, a 1x1 output projection; a down step is a
stride-2 conv3x3, an up step nearest x2 and a conv3x3; the time embedding is sin(base) then
Linear(base, 4 base), SiLU, Linear(4 base, 4 base).
"""
import argparse
import json
import math
import struct

# (name, triplane side, input channels, base width, width factors, res blocks per level,
#  attention at these sides)
UNETS = [
    ("paper (SSDNeRF cars)", 128, 18, 128, [1, 2, 2, 4, 4], 2, [32, 16, 8]),
    ("2-core plan", 32, 18, 32, [1, 2, 2, 4], 2, [8, 4]),
    ("cars.json (the plan at base 16)", 32, 18, 16, [1, 2, 2, 4], 2, [8, 4]),
]


def unet(side, c_in, base, factors, n_res, attn_sides):
    """(parameters, multiply-adds of one forward pass for one sample)."""
    emb = 4 * base
    attn_scales = [side // s for s in attn_sides]
    params, macs = 0, 0
    hw = side * side

    def conv(i, o, k, at_hw):
        nonlocal params, macs
        params += i * o * k * k + o
        macs += i * o * k * k * at_hw

    def norm(c):
        nonlocal params
        params += 2 * c

    def linear(i, o):
        nonlocal params
        params += i * o + o

    def resblock(i, o, at_hw):
        norm(i)
        conv(i, o, 3, at_hw)
        norm(o)
        linear(emb, 2 * o)
        conv(o, o, 3, at_hw)
        if i != o:
            conv(i, o, 1, at_hw)

    def attention(c, at_hw):
        nonlocal macs
        norm(c)
        conv(c, 3 * c, 1, at_hw)
        conv(c, c, 1, at_hw)
        macs += 2 * at_hw * at_hw * c  # q.k and weights.v over all heads

    linear(base, emb)
    linear(emb, emb)
    conv(c_in, base, 3, hw)
    skips, scale, c = [base], 1, base
    for level, f in enumerate(factors):
        for _ in range(n_res):
            resblock(c, base * f, hw)
            c = base * f
            if scale in attn_scales:
                attention(c, hw)
            skips.append(c)
        if level != len(factors) - 1:
            hw //= 4
            conv(c, c, 3, hw)
            skips.append(c)
            scale *= 2
    resblock(c, c, hw)
    attention(c, hw)
    resblock(c, c, hw)
    for level, f in enumerate(factors[::-1]):
        for idx in range(n_res + 1):
            resblock(c + skips.pop(), base * f, hw)
            c = base * f
            if scale in attn_scales:
                attention(c, hw)
            if level != len(factors) - 1 and idx == n_res:
                hw *= 4
                conv(c, c, 3, hw)
                scale //= 2
    norm(c)
    conv(c, c_in, 3, hw)
    return params, macs


def decoder_params(features=18, hidden=64, sh=16):
    """SSDNeRF's TriPlaneDecoder: Linear(18, 64); density Linear(64, 1); direction Linear(16, 64)
    added before the activation; colour Linear(64, 3)."""
    return (features * hidden + hidden) + (hidden + 1) + (sh * hidden + hidden) + (hidden * 3 + 3)


def f32(x):
    return struct.unpack("f", struct.pack("f", x))[0]


def ddim_timesteps(n, t_total=1000):
    """torch.arange(start=T-1, end=-1, step=-(T/n)).long(): float32 values, truncated."""
    step = -(t_total / n)
    length = math.ceil((-1 - (t_total - 1)) / step)
    return [int(f32((t_total - 1) + step * i)) for i in range(length)]


def alpha_bar(t, t_total=1000, beta_0=1e-4, beta_t=2e-2):
    """Linear betas (np.linspace(beta_0, beta_T, T)), alpha-bar = prod(1 - beta) up to t."""
    a = 1.0
    for i in range(t + 1):
        a *= 1.0 - (beta_0 + (beta_t - beta_0) * i / (t_total - 1))
    return a


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rows = []
    for name, side, c_in, base, factors, n_res, attn in UNETS:
        p, m = unet(side, c_in, base, factors, n_res, attn)
        rows.append({"unet": name, "side": side, "base": base, "factors": factors, "params": p,
                     "gmac_forward_per_sample": m / 1e9})
    out = {
        "unets": rows,
        "decoder_params": decoder_params(),
        "ddim_50": ddim_timesteps(50),
        "ddim_75": ddim_timesteps(75),
        "alpha_bar": {"499": alpha_bar(499), "999": alpha_bar(999)},
    }
    if a.json:
        print(json.dumps(out, indent=1))
        return
    print("| U-Net | triplane side | base | widths | parameters | GMAC per forward, one sample |")
    print("|---|---:|---:|---|---:|---:|")
    for r in rows:
        print(f"| {r['unet']} | {r['side']} | {r['base']} | {r['factors']} | {r['params']:,} | "
              f"{r['gmac_forward_per_sample']:.3f} |")
    print(f"\ndecoder parameters: {out['decoder_params']:,}")
    for n in (50, 75):
        ts = out[f"ddim_{n}"]
        print(f"DDIM {n}: {len(ts)} steps, {ts[:4]} ... {ts[-3:]}")
    print(f"alpha-bar(499) = {out['alpha_bar']['499']:.10g}, alpha-bar(999) = {out['alpha_bar']['999']:.10g}")


if __name__ == "__main__":
    main()
