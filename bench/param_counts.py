"""Parameter counts per preset and variant: inference path vs training-only dense heads.

    python bench/param_counts.py [--variant geosem]

Models are built on the meta device (no memory is allocated), so the 5B preset prints in seconds.
The inference path is what an export holds (video expert, action expert, embeddings, heads of
the flow); the dense heads (`dense.*`) exist only in training. The autoencoder is counted apart.
"""

from __future__ import annotations

import argparse

import torch

from model.network.autoencoder import ImageAutoencoder
from model.network.config import PRESETS, make_config
from model.network.wam import GeoSemWAM


def split_counts(model) -> dict[str, int]:
    out = {"video expert": 0, "action expert": 0, "dense heads": 0}
    for name, p in model.named_parameters():
        if name.startswith(model.training_only_prefixes):
            out["dense heads"] += p.numel()
        elif ".action." in name or name.startswith("action_"):
            out["action expert"] += p.numel()
        else:
            out["video expert"] += p.numel()
    return out


def fmt(n: int) -> str:
    return f"{n / 1e9:.3f}B" if n >= 1e9 else f"{n / 1e6:.2f}M"


def step_flops(preset: str, variant: str, batch: int = 32, text_len: int = 8) -> tuple[float, float]:
    """(forward+backward GFLOP of one training step, GFLOP of one deployable inference call),
    counted by torch's FlopCounterMode (matmuls, convolutions, attention: model/training/flops.py)."""
    from model.training.flops import flop_counter

    cfg = make_config(preset, variant)
    model = GeoSemWAM(cfg)
    K, C, (h, w), (Ho, Wo) = cfg.future_frames, cfg.autoencoder.latent_channels, cfg.latent_size, cfg.aux_size
    b = dict(
        latents=torch.randn(batch, 1 + K, C, h, w),
        frame_mask=torch.ones(batch, K, dtype=torch.bool),
        actions=torch.rand(batch, cfg.chunk_size, cfg.action_dim) * 2 - 1,
        action_mask=torch.ones(batch, cfg.chunk_size, dtype=torch.bool),
        state=torch.zeros(batch, cfg.state_dim),
        text=torch.randn(batch, text_len, cfg.text_dim),
        text_mask=torch.ones(batch, text_len, dtype=torch.bool),
        depth=torch.ones(batch, K, Ho, Wo),
        seg=torch.zeros(batch, K, Ho, Wo, dtype=torch.long),
    )
    with flop_counter() as fc:
        model(b)["loss"].backward()
    train = fc.get_total_flops() / 1e9
    ae = ImageAutoencoder(cfg.autoencoder)
    with flop_counter() as fc:
        z = ae.encode(torch.rand(1, 3, *cfg.mosaic_size))
        model.predict_actions(z, b["state"][:1], b["text"][:1], b["text_mask"][:1])
    return train, fc.get_total_flops() / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="geosem")
    ap.add_argument("--flops", action="store_true", help="also count FLOPs of a tiny training step and inference call")
    args = ap.parse_args()
    cols = ("video expert", "action expert", "inference path", "dense heads", "autoencoder", "tokens/frame")
    print(f"variant {args.variant}")
    print(f"{'preset':<11}" + "".join(f"{c:>16}" for c in cols))
    for preset in PRESETS:
        cfg = make_config(preset, args.variant)
        with torch.device("meta"):
            model = GeoSemWAM(cfg)
            ae = ImageAutoencoder(cfg.autoencoder)
        c = split_counts(model)
        inference = c["video expert"] + c["action expert"]
        assert inference == sum(t.numel() for k, t in model.inference_state_dict().items() if not k.startswith("rope"))
        vals = (c["video expert"], c["action expert"], inference, c["dense heads"], sum(p.numel() for p in ae.parameters()))
        print(f"{preset:<11}" + "".join(f"{fmt(v):>16}" for v in vals) + f"{cfg.tokens_per_frame:>16}")
    if args.flops:
        torch.set_num_threads(1)
        print("\ntiny, batch 32: GFLOP per training step (fwd+bwd) | GFLOP per inference call (AE + prefill + Euler)")
        for variant in ("plain", "rgb", "geo", "sem", "geosem"):
            train, infer = step_flops("tiny", variant)
            print(f"  {variant:<8}{train:>10.1f}{infer:>10.3f}")


if __name__ == "__main__":
    main()
