"""How `make train-cars` reconstructs a car and scores it, from a generator manifest's
`evaluation`: shared by benches/train_cars.py (the table) and benches/recon_probe.py (settings
tried on the validation cars), so that a probe runs what the table runs. Standard library only.
"""

# `evaluation`'s fields where the manifest leaves them out (SSDNeRF's settings).
DEFAULTS = {"views": [1, 2, 3, 4], "baselines": ["fit", "mean", "nearest"], "baseline_views": [1],
            "ddim_steps": 75, "rays": 16384, "samples": 64, "finetune_scale": 1.0, "score_every": 1,
            "unconditional": 8, "guidance_scale": None, "guidance_rays": None, "draws": 1, "pick": "best",
            "seed": 0}


def evaluation(manifest):
    ev = dict(DEFAULTS)
    ev.update(manifest.get("evaluation", {}))
    return ev


def conditioning(k):
    """SSDNeRF's conditioning views of the 251-view spiral."""
    if k == 1:
        return [64]
    if k == 2:
        return [64, 104]
    return [round(250 * i / (k - 1)) for i in range(k)]


def finetune_outer(ev, k):
    return max(1, round({1: 25, 2: 50, 3: 50}.get(k, 100) * ev["finetune_scale"]))


def reconstruct_args(ev, method, k):
    """`reconstruct`'s settings for `method` from `k` views, as flag-value pairs."""
    args = ["--seed", ev["seed"], "--ddim-steps", ev["ddim_steps"], "--rays", ev["rays"],
            "--samples", ev["samples"], "--finetune-outer", finetune_outer(ev, k)]
    if method == "guided" and ev["guidance_scale"] is not None:
        args += ["--guidance-scale", ev["guidance_scale"]]
    if method == "guided" and ev["guidance_rays"] is not None:
        args += ["--guidance-rays", ev["guidance_rays"]]
    if method == "guided" and ev["draws"] != 1:
        args += ["--draws", ev["draws"], "--pick", ev["pick"]]
    return args


def eval_args(ev, views):
    """`eval --srn`'s settings for a reconstruction from `views`."""
    return ["--exclude", ",".join(map(str, views)), "--every", ev["score_every"], "--samples", ev["samples"]]
