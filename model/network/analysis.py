"""The model's analysis paths, beside the deployable one: joint denoising of the future video
with the actions (`imagine`), the dense heads on given future latents (`predict_dense`, for
probing and the dense metrics) and the current frame's video tokens after chosen blocks
(`video_tokens`, for the representation probes).

    out = model.imagine(latent0, state, text, text_mask)          # {"actions", "latents"}
    heads = model.predict_dense(latent0, future, state, text, text_mask)
    tokens = model.video_tokens(latent0, state, text, text_mask, layers=[1, 3])

A mixin of GeoSemWAM (it uses the model's joint pass and prefill), so that parameter names stay
those of the model.
"""

from __future__ import annotations

import torch

from . import flow
from .waypoints import shift_positions


class AnalysisMixin:
    @torch.inference_mode()
    def imagine(self, latent0, state, text, text_mask, noise=None, video_noise=None, steps=None, pixels=None) -> dict:
        """Joint denoising of the K future latents and the actions (the reference's slower 'joint'
        mode). Returns {"actions": (B, H, A), "latents": (B, K, C, h, w) normalized}."""
        cfg = self.config
        if self.video_head is None:
            raise ValueError(f"imagine needs the video head, which variant {cfg.variant!r} (lambda_rgb = 0) lacks")
        B = latent0.shape[0]
        C, (h, w) = cfg.autoencoder.latent_channels, cfg.latent_size
        a = noise if noise is not None else torch.randn(B, cfg.chunk_size, cfg.action_dim, device=latent0.device, dtype=latent0.dtype)
        z = video_noise if video_noise is not None else torch.randn(B, cfg.future_frames, C, h, w, device=latent0.device, dtype=latent0.dtype)
        self._check_chunk(a.shape[1])
        steps = steps or cfg.flow.sample_steps
        levels = flow.sample_schedule(steps, cfg.flow.sample_shift, device=latent0.device, dtype=latent0.dtype)
        for i in range(steps):
            s = levels[i].expand(B)
            v_vid, v_act = self.joint_velocity(latent0, z, s, a, s, state, text, text_mask, pixels)
            ds = levels[i + 1] - levels[i]
            z, a = z + ds * v_vid, a + ds * v_act
        if cfg.pixel_relative:  # the denoised positions are offsets from the predicted waypoint
            a = shift_positions(a, self._reference(state, self.pixel_encoder.encode(
                pixels, state.dtype, self.instruction_vector(text, text_mask), state)[2]), 1.0)
        return {"actions": a, "latents": z}

    @torch.no_grad()
    def predict_dense(self, latent0, future, state, text, text_mask, s_video=None, pixels=None) -> dict[str, torch.Tensor]:
        """The dense heads on given future latents (B, K, C, h, w), at noise level s_video (B,)
        (default 0: clean, the end point of denoising). Returns {"depth": (B, K, Ho, Wo) normalized
        depth in [0, 1], "seg": (B, K, classes, Ho, Wo) logits} for the heads that exist; {} if none.
        Video tokens never attend to actions, so no action input is needed (a zero chunk fills it)."""
        if self.dense is None:
            return {}
        cfg = self.config
        B, K = future.shape[:2]
        s = s_video if s_video is not None else future.new_zeros(B)
        video = torch.cat([latent0[:, None], future], dim=1)  # (B, 1+K, C, h, w)
        actions = future.new_zeros(B, cfg.chunk_size, cfg.action_dim)
        *_, tapped = self._joint(video, s, actions, future.new_ones(B), state, text, text_mask, cfg.dense_taps, pixels)
        return self.dense([tapped[t] for t in cfg.dense_taps], K)

    @torch.no_grad()
    def video_tokens(self, latent0, state, text, text_mask, layers, pixels=None) -> dict[int, torch.Tensor]:
        """Current-frame video tokens after each requested block: {layer: (B, N, Dv)}, N = gh*gw
        row-major over `token_grid` (state token excluded). No noise, no future frames."""
        layers = sorted({int(i) for i in layers})
        bad = [i for i in layers if not 0 <= i < self.config.depth]
        if bad:
            raise ValueError(f"layers {bad} are not block indices in [0, {self.config.depth})")
        N = self.config.tokens_per_frame
        _, outputs = self.prefill(latent0, state, text, text_mask, collect=layers, pixels=pixels)
        return {i: outputs[i][:, :N] for i in layers}
