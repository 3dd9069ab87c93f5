"""Named model sizes (DiT's DiT_models): ModelConfig fields over the defaults, and the
TrainConfig defaults that suit each (applied by model/training/runconfig.py). `make_config` in
model/network/config.py builds a ModelConfig from one."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Preset:
    """A named size: ModelConfig fields over the defaults, and the TrainConfig defaults
    (model/training/runconfig.py) that suit it; a preset without `train` keeps TrainConfig's own."""

    model: dict
    train: dict = field(default_factory=dict)


# Named size presets (DiT's DiT_models). Parameter counts (video expert + action expert +
# embeddings = inference path; dense heads apart) as printed by bench/param_counts.py:
#   tiny       1.29M video + 0.48M action = 1.76M inference path (+ 0.14M geosem dense heads),
#              AE 0.25M; 72 tokens per frame
#   small      7.06M video + 2.60M action = 9.66M (+ 1.21M dense heads), AE 1.0M; 128 tokens per frame
#   wan2.2-5b  4.988B video expert + 1.017B action expert (+ 39M dense heads). Facts sheet:
#              30 x 3072, 24 x 128 heads, FFN 14336 as Wan2.2-TI2V-5B; action expert 1024 wide,
#              FFN 4096, QKV 1024 -> 3072
#
# Training defaults: `tiny` is sized for about 30 minutes on the 2-core CPU with 50 easy-pick
# demos (docs/training.md, "The tiny budget"), from process CPU time, which load on a shared
# machine barely changes: a geosem step at batch 16 costs 0.85 s on one thread (rgb 0.68, ratio
# 1.25), an AE step on 48 px crops at batch 32 0.14 s. The lr is above the reference's 1e-4,
# which fine-tunes a pretrained 5B model over tens of thousands of steps; a 2M model from
# scratch in ~2k steps needs a larger one (nanoGPT-scale models use 6e-4..1e-3). Not swept here.
PRESETS: dict[str, Preset] = {
    # 2 cameras at 96 px -> 96 x 192 mosaic -> 12 x 24 latent -> 6 x 12 = 72 tokens per frame.
    "tiny": Preset(
        model=dict(
            image_size=(96, 96),
            autoencoder=dict(latent_channels=8, downsample=8, widths=(16, 32, 64)),
            patch_size=2,
            depth=4,
            video_dim=128,
            video_ffn=512,
            action_dim_model=64,
            action_ffn=256,
            heads=4,
            head_dim=32,
            chunk_size=16,
            future_frames=2,
            frame_stride=8,
            aux_size=(48, 96),
            dense=dict(features=16, reassemble_channels=(16, 32, 48, 64)),
        ),
        train=dict(steps=2000, ae_steps=1000, batch_size=16, lr=5e-4, val_every=500, ckpt_every=500),
    ),
    "small": Preset(
        model=dict(
            image_size=(128, 128),
            autoencoder=dict(latent_channels=16, downsample=8, widths=(32, 64, 128)),
            patch_size=2,
            depth=6,
            video_dim=256,
            video_ffn=1024,
            action_dim_model=128,
            action_ffn=512,
            heads=8,
            head_dim=32,
            chunk_size=32,
            future_frames=2,
            frame_stride=16,
            aux_size=(64, 128),
            dense=dict(features=64, reassemble_channels=(32, 64, 96, 128)),
        ),
    ),
    # The paper's backbone: Wan2.2-TI2V-5B (30 layers, 3072 hidden, 24 heads x 128, FFN 14336),
    # 16x VAE with 48 channels + patch 2; chunk 32 with 2 future latent frames (the reference design).
    "wan2.2-5b": Preset(
        model=dict(
            image_size=(256, 256),
            autoencoder=dict(latent_channels=48, downsample=16, widths=(64, 128, 256, 512)),
            patch_size=2,
            depth=30,
            video_dim=3072,
            video_ffn=14336,
            action_dim_model=1024,
            action_ffn=4096,
            heads=24,
            head_dim=128,
            time_freq_dim=256,
            chunk_size=32,
            future_frames=2,
            frame_stride=16,
            aux_size=(128, 256),
            dense=dict(features=256, reassemble_channels=(256, 512, 1024, 1024)),
        ),
    ),
}


DEFAULT_PRESET = "tiny"
