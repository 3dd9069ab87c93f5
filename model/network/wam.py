"""GeoSem-WAM: the MoT world action model, its training objective and its inference modes.

    model = GeoSemWAM(make_config("tiny", "geosem"))
    losses = model(batch)                       # {"rgb", "geo", "sem", "act", "loss"}
    actions = model.predict_actions(latent0, state, text, text_mask)   # deployable path
    out = model.imagine(latent0, state, text, text_mask)               # joint video + actions (model/network/analysis.py)

Joint token sequence (video expert stream first, then the action expert stream):

    [ frame 0: gh*gw tokens | frames 1..K: K*gh*gw tokens | actions: H tokens ]
      CUR, t = 0 (clean)      FUT, t = s_video             ACT, t = s_action

The robot state reaches both experts as one more token of the cross-attention context, after
the instruction's tokens (ModelConfig.state_input "context", the reference code's path; the pixel
pathway's keypoint tokens follow it: model/network/context.py). With state_input "token" it is one more
token of the video expert's CUR group instead: every group attends to CUR, so both experts see
it, and CUR never attends outside itself, so it does not break the K/V cache; its 3D RoPE
position is (t = -1, 0, 0), just before frame 0.

The deployable path is: video expert once over CUR (prefill, per-layer K/V cached), then H action
tokens alone for `sample_steps` Euler steps. Dense heads (`dense.*`) and, unless its prediction
is an input, the pathway's waypoint head (`pixel_encoder.waypoint_head.*`) are training only and
not in `inference_state_dict()` (`GeoSemWAM.training_only_prefixes`).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from . import flow
from .analysis import AnalysisMixin
from .config import ModelConfig
from .context import ContextMixin
from .dpt import DenseHeads
from .layers import StateEmbedding, batch_mean, masked_mean, patchify, rope_1d, rope_3d, rope_rotations, unpatchify
from .mot import FinalLayer, MoTBlock, Part, TextProjection, TimeEmbedding
from .pixel_encoder import PixelEncoder
from .waypoints import WaypointHead, shift_positions


class GeoSemWAM(ContextMixin, AnalysisMixin, nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        cfg = self.config = config
        C, p = cfg.autoencoder.latent_channels, cfg.patch_size
        Dv, Da = cfg.video_dim, cfg.action_dim_model
        # Inputs. The patch embedding is a linear map of p x p latent patches (Wan: Conv3d (1, 2, 2)).
        self.patch_embed = nn.Linear(C * p * p, Dv)
        # Optionally a trained pixel pathway: keypoint context tokens of the current frame, and
        # the waypoint head on its keypoints (ours).
        self.pixel_encoder = PixelEncoder(cfg) if cfg.pixel_widths else None
        # The state as a context token at the text width (reference code: its proprio encoder) or
        # as a current-frame token at the video width (ModelConfig.state_input).
        columns = cfg.state_columns
        columns = None if columns == tuple(range(cfg.state_dim)) else columns  # None: the whole state, as before the option
        self.state_embed = (StateEmbedding(cfg.state_dim, cfg.text_dim if cfg.state_input == "context" else Dv,
                                           cfg.state_dropout, columns)
                            if cfg.state_input != "none" else None)
        self.action_embed = nn.Linear(cfg.action_dim, Da)
        # Per-expert conditioning.
        self.video_time = TimeEmbedding(cfg.time_freq_dim, Dv)
        self.action_time = TimeEmbedding(cfg.time_freq_dim, Da)
        self.video_text = TextProjection(cfg.text_dim, Dv)
        self.action_text = TextProjection(cfg.text_dim, Da)
        # Trunk.
        self.blocks = nn.ModuleList(MoTBlock(cfg) for _ in range(cfg.depth))
        # Heads. The video head exists only when the video loss does; dense heads only for geo / sem.
        self.action_head = FinalLayer(Da, cfg.action_dim)
        self.video_head = FinalLayer(Dv, C * p * p) if cfg.loss.rgb > 0 else None
        geo, sem = cfg.loss.geo > 0, cfg.loss.sem > 0
        self.dense = DenseHeads(cfg, geometry=geo, semantic=sem) if (geo or sem) else None
        self._build_positions()
        self.initialize_weights()

    # ----------------------------------------------------------------------------------------
    def _build_positions(self):
        cfg = self.config
        gh, gw = cfg.token_grid
        frames = 1 + cfg.future_frames
        t, i, j = torch.meshgrid(torch.arange(frames), torch.arange(gh), torch.arange(gw), indexing="ij")
        video_pos = torch.stack([t, i, j], -1).reshape(-1, 3)  # (F*gh*gw, 3) frame-major like patchify
        state_pos = torch.tensor([[-1, 0, 0]])
        # Angles (not rotation tables) as buffers so that .double() / .to() convert them; the
        # rotations are built once per forward. Non-persistent: derived from the config.
        self.register_buffer("rope_video", rope_3d(video_pos, cfg.head_dim, cfg.rope_theta), persistent=False)
        self.register_buffer("rope_state", rope_3d(state_pos, cfg.head_dim, cfg.rope_theta), persistent=False)
        self.register_buffer(
            "rope_action", rope_1d(torch.arange(cfg.chunk_size), cfg.head_dim, cfg.rope_theta), persistent=False
        )

    def initialize_weights(self):
        # Linear layers: Xavier uniform, zero bias (DiT / Wan init).
        def _basic(m):
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

        for mod in (self.patch_embed, self.state_embed, self.action_embed, self.video_text, self.action_text, self.blocks):
            if mod is not None:
                mod.apply(_basic)
        # Timestep MLPs: N(0, 0.02) as in DiT.
        for te in (self.video_time, self.action_time):
            for m in te.mlp:
                if isinstance(m, nn.Linear):
                    nn.init.normal_(m.weight, std=0.02)
                    nn.init.zeros_(m.bias)
            # adaLN-Zero: the modulation projections start at zero, so every gate is 0 and every
            # adaLN-gated branch (self-attention, FFN) starts as the identity (DiT Sec. 3.2).
            nn.init.zeros_(te.proj.weight)
            nn.init.zeros_(te.proj.bias)
        for blk in self.blocks:
            for e in (blk.video, blk.action):
                nn.init.zeros_(e.modulation)
                # The cross-attention branch is not gated (Wan), so zero its output projection
                # instead: it too starts as a no-op.
                nn.init.zeros_(e.cross_o.weight)
                nn.init.zeros_(e.cross_o.bias)
        # Output heads start at zero velocity (DiT zero-inits its final layer).
        for head in (self.action_head, self.video_head):
            if head is not None:
                nn.init.zeros_(head.modulation)
                nn.init.zeros_(head.linear.weight)
                nn.init.zeros_(head.linear.bias)
        # Dense heads keep PyTorch's default conv init (DPT trains its heads from scratch so).

    # ----------------------------------------------------------------------------------------
    @property
    def token_grid(self) -> tuple[int, int]:
        """(gh, gw) video tokens per frame, row-major in `video_tokens` outputs."""
        return self.config.token_grid

    @property
    def camera_columns(self) -> dict[str, slice]:
        """Token-grid columns of each camera (cameras side by side in the mosaic)."""
        per = self.config.token_grid[1] // len(self.config.cameras)
        return {c: slice(i * per, (i + 1) * per) for i, c in enumerate(self.config.cameras)}

    @property
    def training_only_prefixes(self) -> tuple[str, ...]:
        """State-dict prefixes of the heads only training uses, dropped from the deployed model:
        the dense heads, the pathway's segmentation head unless it gates the keypoints
        (pixel_seg_gate), and its waypoint head unless its prediction is an input."""
        heads = ("dense.",) if self.config.pixel_seg_gate else ("dense.", "pixel_encoder.seg_heads.")
        return heads if self.config.pixel_waypoint_input else heads + ("pixel_encoder.waypoint_head.",)

    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        """The tensors of the deployable model: everything but the training-only heads."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(self.training_only_prefixes)}

    def load_inference_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Load an exported (head-free) state dict; the training-only heads, if any, keep their values."""
        missing, unexpected = self.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.startswith(self.training_only_prefixes)]
        if missing or unexpected:
            raise KeyError(f"state dict does not match the model: missing {missing[:5]}, unexpected {unexpected[:5]}")

    def num_parameters(self, inference_only: bool = False) -> int:
        drop = self.training_only_prefixes
        return sum(p.numel() for n, p in self.named_parameters() if not (inference_only and n.startswith(drop)))

    # Token construction ---------------------------------------------------------------------
    def _video_parts(self, video_latents, state, s_video, grid=None) -> list[Part]:
        """video_latents (B, F, C, h, w) with frame 0 clean -> [CUR (frame 0, + the state token
        with state_input "token")] + [FUT] if F > 1. grid: the pathway's current-frame tokens
        (B, N, Dv) with pixel_fuse, added to frame 0's ("add") or in their place ("replace")."""
        cfg = self.config
        B, Fr = video_latents.shape[:2]
        N = cfg.tokens_per_frame
        x = self.patch_embed(patchify(video_latents, cfg.patch_size))  # (B, F*N, Dv)
        cur, ang = x[:, :N], self.rope_video[:N]  # (B, N, Dv), (N, hd/2)
        if cfg.pixel_fuse != "none":
            if grid is None:
                raise ValueError("this model fuses the pixel pathway into its current frame (pixel_fuse): pass the pixels")
            cur = cur + grid if cfg.pixel_fuse == "add" else grid.to(cur.dtype)
        if cfg.state_input == "token":
            cur = torch.cat([cur, self.state_embed(state)[:, None]], dim=1)  # (B, N + 1, Dv)
            ang = torch.cat([ang, self.rope_state])  # (N + 1, hd/2)
        zero = torch.zeros(B, 1, device=x.device, dtype=x.dtype)
        if Fr == 1:
            _, mod = self.video_time(zero)  # (B, 1, 6, Dv)
            return [Part(cur, mod, rope_rotations(ang, x.dtype))]
        b = s_video.shape[0]  # FUT of the first b samples (LossConfig.future_fraction)
        if b == B:
            _, mod = self.video_time(torch.cat([zero, s_video[:, None]], dim=1))  # (B, 2, 6, Dv): CUR clean, FUT noisy
            mod_cur, mod_fut = mod[:, :1], mod[:, 1:]
        else:
            mod_cur, mod_fut = self.video_time(zero)[1], self.video_time(s_video[:, None])[1]
        fut = Part(x[:b, N:], mod_fut, rope_rotations(self.rope_video[N : Fr * N], x.dtype))  # (b, K*N, Dv)
        return [Part(cur, mod_cur, rope_rotations(ang, x.dtype)), fut]

    def _action_part(self, actions_noisy, s_action, rot=None, time=None) -> tuple[Part, torch.Tensor]:
        H = actions_noisy.shape[1]
        x = self.action_embed(actions_noisy)  # (B, H, Da)
        # (B, 1, Da), (B, 1, 6, Da): one level per sample; `time` passes them precomputed
        emb, mod = time if time is not None else self.action_time(s_action[:, None])
        if rot is None:
            rot = rope_rotations(self.rope_action[:H], x.dtype)
        return Part(x, mod, rot), emb

    def _check_chunk(self, H):
        if H > self.config.chunk_size:
            raise ValueError(f"action chunk length {H} exceeds the model's chunk_size {self.config.chunk_size}")

    # Joint pass (training, imagine) ---------------------------------------------------------
    def _joint(self, video_latents, s_video, actions_noisy, s_action, state, text, text_mask, taps=(), pixels=None,
               pixel_tokens=None, pixel_grid=None, expert_state=None):
        """Full MoT pass. video_latents (B, 1+K, C, h, w) with frame 0 clean. `pixel_tokens` (and
        `pixel_grid`, with pixel_fuse, and `expert_state`, `_expert_state`'s): the pathway's output
        for `pixels`, when the caller has it already (the waypoint loss).

        Returns (video out (B, K*N, Dv) future tokens or None, action out (B, H, Da), action time
        emb, video time emb of FUT, {tap: (B, K*N, Dv)}).
        """
        Fr = video_latents.shape[1]
        grid = pixel_grid
        if self.pixel_encoder is not None and pixel_tokens is None:
            pixel_tokens, _, way, grid = self.pixel_encoder.encode(pixels, instruction=self.instruction_vector(text, text_mask),
                                                                    state=state)
            expert_state = self._expert_state(state, way)
        expert_state = state if expert_state is None else expert_state
        ctx_v, ctx_a, tmask = self._text_contexts(text, text_mask, expert_state, pixel_tokens)
        video = self._video_parts(video_latents, expert_state, s_video, grid)
        action, emb_a = self._action_part(actions_noisy, s_action)
        tapped, last = {}, len(self.blocks) - 1
        for i, (blk, ckv) in enumerate(zip(self.blocks, self._context_kv(ctx_v, ctx_a))):
            # Nothing reads CUR's tokens after the last block (the other parts have its K/V).
            xv, action.x, _ = blk(video, action, ckv, tmask, cur_out=i < last)
            for part, x in zip(video, xv):
                part.x = x
            if i in taps:
                tapped[i] = video[1].x
        emb_v = None
        if Fr > 1:
            emb_v, _ = self.video_time(s_video[:, None])  # (B, 1, Dv)
        return (video[1].x if Fr > 1 else None), action.x, emb_a, emb_v, tapped

    def joint_velocity(self, latent0, future_noisy, s_video, actions_noisy, s_action, state, text, text_mask, pixels=None):
        """Velocities of the full joint forward: (video (B, K, C, h, w) or None, actions (B, H, A))."""
        video = torch.cat([latent0[:, None], future_noisy], dim=1)  # (B, 1+K, C, h, w)
        xv, xa, emb_a, emb_v, _ = self._joint(video, s_video, actions_noisy, s_action, state, text, text_mask, (), pixels)
        v_act = self.action_head(xa, emb_a)  # (B, H, A)
        v_vid = None
        if self.video_head is not None:
            cfg = self.config
            v_vid = unpatchify(self.video_head(xv, emb_v), future_noisy.shape[1], cfg.autoencoder.latent_channels,
                               cfg.token_grid, cfg.patch_size)
        return v_vid, v_act

    # Training objective ---------------------------------------------------------------------
    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """Losses of one batch.

        batch: latents (B, 1+K, C, h, w) normalized AE latents (frame 0 = current);
        frame_mask (B, K) bool; actions (B, H, A) in [-1, 1]; action_mask (B, H) bool;
        state (B, S) in [-1, 1]; text (B, L, Dt), text_mask (B, L) bool; pixels (B, 3, H, n*W)
        in [0, 1], the current frame (pixel pathway only);
        depth (B, K, Ho, Wo) metres (geo on); seg (B, K, Ho, Wo) long (sem on).
        Returns {"rgb", "geo", "sem", "act", "loss"}; terms switched off are 0 and not computed.
        """
        cfg, w = self.config, self.config.loss
        lat, actions = batch["latents"], batch["actions"]
        B, Fr = lat.shape[:2]
        K = Fr - 1
        self._check_chunk(actions.shape[1])
        dev = lat.device
        zero = lat.new_zeros(())
        out = {"rgb": zero, "geo": zero, "sem": zero}
        # The pathway runs once: its tokens feed the experts, its keypoints the waypoint head.
        path_losses = {}
        pixel_tokens, keypoints, way, grid = (self.pixel_encoder.encode(
            batch.get("pixels"), instruction=self.instruction_vector(batch["text"], batch["text_mask"], batch.get("film")),
            state=batch["state"], seg=batch.get("pixel_seg") if cfg.pixel_seg else None, losses=path_losses)
            if self.pixel_encoder is not None else (None,) * 4)
        way = self._waypoint_prediction(keypoints, way)
        reference = self._reference(batch["state"], way)
        if reference is not None:  # pixel_relative: the experts learn offsets from the predicted waypoint
            actions = shift_positions(actions, reference, -1.0)
        # Actions: one shifted-uniform level per sample, independent of the video level (the reference design).
        s_a = flow.sample_levels(B, cfg.flow.action_shift, device=dev)
        eps_a = torch.randn_like(actions)
        a_noisy = flow.interpolate(actions, eps_a, s_a)
        if w.uses_future:
            if K < 1 or K > cfg.future_frames:
                raise ValueError(f"batch has {K} future frames; this model needs 1..{cfg.future_frames}")
            b = w.future_samples(B)  # the samples with FUT
            s_v = flow.sample_levels(b, cfg.flow.video_shift, device=dev)
            z_fut = lat[:b, 1:]
            eps_v = torch.randn_like(z_fut)
            fut = flow.interpolate(z_fut, eps_v, s_v)
            fut = fut if b == B else torch.cat([fut, lat[b:, 1:]])  # the others' future: ignored (_video_parts)
            video = torch.cat([lat[:, :1], fut], dim=1)  # frame 0 stays clean
        else:
            # plain: no future frame enters the network, so no video or dense loss can exist.
            s_v, video = None, lat[:, :1]
        taps = cfg.dense_taps if self.dense is not None else ()
        xv, xa, emb_a, emb_v, tapped = self._joint(video, s_v, a_noisy, s_a, batch["state"], batch["text"],
                                                   batch["text_mask"], taps, batch.get("pixels"), pixel_tokens, grid,
                                                   self._expert_state(batch["state"], way))
        # Action flow loss: MSE per step, padded steps masked, optionally the bell weight per sample.
        err_a = (self.action_head(xa, emb_a) - flow.velocity_target(actions, eps_a)).pow(2).mean(-1)  # (B, H)
        per, valid = masked_mean(err_a, batch.get("action_mask"))
        out["act"] = batch_mean(per, valid, self._weight(s_a, cfg.flow.action_shift, cfg.flow.action_bell_weight))
        frame_mask = batch.get("frame_mask")
        if frame_mask is not None and s_v is not None:
            frame_mask = frame_mask[: s_v.shape[0], :K]
        if self.video_head is not None:
            v = unpatchify(
                self.video_head(xv, emb_v), K, cfg.autoencoder.latent_channels, cfg.token_grid, cfg.patch_size
            )  # (B, K, C, h, w)
            err_v = (v - flow.velocity_target(z_fut, eps_v)).pow(2).flatten(2).mean(-1)  # (B, K)
            per, valid = masked_mean(err_v, frame_mask)
            out["rgb"] = batch_mean(per, valid, self._weight(s_v, cfg.flow.video_shift, cfg.flow.bell_weight))
        if self.dense is not None:
            gate = cfg.dense.gate_weight(s_v)  # (b,) or None: which noise levels the heads learn from
            dense_batch = {k: batch[k][: s_v.shape[0]] for k in ("depth", "seg") if k in batch}
            out.update(self.dense.losses([tapped[t] for t in taps], K, dense_batch, frame_mask, gate))
        out["loss"] = w.rgb * out["rgb"] + w.geo * out["geo"] + w.sem * out["sem"] + w.act * out["act"]
        if cfg.pixel_waypoints:
            out["way"] = WaypointHead.prediction_loss(way, batch["waypoints"], batch["waypoints_ahead"])
            if batch.get("pixels_aug") is not None:  # the augmented second stream (model/training/augment.py)
                out["way"] = 0.5 * (out["way"] + self._augmented_waypoint_loss(batch, path_losses))
            out["loss"] = out["loss"] + cfg.pixel_waypoints * out["way"]
        if path_losses:  # pixel_seg: the pathway's own segmentation loss, the mean over both streams
            out["pseg"] = sum(path_losses.values()) / len(path_losses)
            out["loss"] = out["loss"] + cfg.pixel_seg * out["pseg"]
        return out

    def _augmented_waypoint_loss(self, batch: dict, path_losses: dict) -> torch.Tensor:
        """The waypoint loss of the pathway's prediction from the augmented copy of the frame (its
        segmentation loss, with pixel_seg, into path_losses["pixel_seg_aug"])."""
        aug = {}
        _, keypoints, way, _ = self.pixel_encoder.encode(batch["pixels_aug"], state=batch["state"], losses=aug,
                                                         seg=batch.get("pixel_seg") if self.config.pixel_seg else None,
                                                         instruction=self.instruction_vector(  # recolor.py's words
                                                             batch.get("text_aug", batch["text"]), batch.get("text_aug_mask", batch["text_mask"]),
                                                             batch.get("film_aug", batch.get("film"))))
        path_losses.update({f"{k}_aug": v for k, v in aug.items()})
        return WaypointHead.prediction_loss(self._waypoint_prediction(keypoints, way), batch["waypoints"],
                                            batch["waypoints_ahead"])

    def waypoints(self) -> nn.Module | None:
        """The pathway's waypoint head (model/network/waypoints.py), or None without one."""
        return None if self.pixel_encoder is None else self.pixel_encoder.waypoint_head

    def _waypoint_prediction(self, keypoints, way):
        """The waypoint head's (B, 6) prediction: the one `encode` made (`way`, the head as an
        input), else the training-only head's on the keypoints, else None (no head)."""
        head = self.waypoints()
        return way if way is not None or head is None else head(keypoints)

    @torch.no_grad()
    def predict_waypoints(self, pixels, instruction=None, state=None) -> torch.Tensor:
        """(B, 6) the waypoint head's normalized grasp and place positions for the current frames
        (`instruction`: the `instruction_vector`, needed with pixel_film; `state`, the normalized
        robot state, with pixel_waypoint_rays)."""
        return self._waypoint_prediction(*self.pixel_encoder.encode(pixels, instruction=instruction, state=state)[1:3])

    @staticmethod
    def _weight(s, shift, on: bool):
        return flow.bell_weight(s, shift) if on else None

    # Inference ------------------------------------------------------------------------------
    @torch.no_grad()
    def sampling_plan(self, steps: int | None = None, dtype=torch.float32, device=None) -> dict:
        """What the Euler loop of `predict_actions` needs that depends on the schedule alone:
        the levels, every step's action time embedding and per-block modulations, the action
        RoPE rotations. Fixed for fixed weights, so a deployed policy computes it once."""
        cfg = self.config
        steps = steps or cfg.flow.sample_steps
        levels = flow.sample_schedule(steps, cfg.flow.sample_shift, device=device, dtype=dtype)  # (steps + 1,)
        emb, mod = self.action_time(levels[:-1, None, None])  # (steps, 1, 1, Da), (steps, 1, 1, 6, Da)
        return {
            "steps": steps,
            "levels": levels,
            "emb": emb,
            "mods": [blk.action.step_modulations(mod) for blk in self.blocks],  # [layer][step] -> 6 tensors
            "rope": rope_rotations(self.rope_action, dtype),
        }

    @torch.no_grad()
    def prefill(self, latent0, state, text=None, text_mask=None, collect=(), context=None, pixels=None):
        """Run the video expert once over CUR (frame 0, and the state token with state_input "token").

        context: `instruction_context(text, text_mask)`, computed here when not given.
        Returns (cache, outputs): cache = {"kv": per-layer (k, v) (B, nh, N+1, hd), "ctx": per-layer
        action cross-attention (k, v), "text_mask", "reference" (pixel_relative's (B, 3), else None)};
        outputs = {layer: (B, N+1, Dv)} for `collect`.
        """
        context = context if context is not None else self.instruction_context(text, text_mask)
        tokens, _, way, grid = (self.pixel_encoder.encode(pixels, state.dtype, context.get("instruction"), state)
                                if self.pixel_encoder is not None else (None,) * 4)
        expert_state = self._expert_state(state, way)
        context = self._with_observation(context, expert_state, tokens)
        tmask = context["text_mask"]
        (cur,) = self._video_parts(latent0[:, None], expert_state, None, grid)
        kvs, outputs, last = [], {}, len(self.blocks) - 1
        for i, (blk, ckv) in enumerate(zip(self.blocks, context["kv"])):
            # CUR attends to CUR only; after the last block only its K/V are needed (unless collected)
            (cur.x,), _, kv = blk([cur], None, ckv, tmask, cur_out=i < last or i in collect)
            kvs.append(kv)
            if i in collect:
                outputs[i] = cur.x
        ctx = [ckv["action"] for ckv in context["kv"]]
        rot = rope_rotations(self.rope_action, latent0.dtype)
        return {"kv": kvs, "ctx": ctx, "text_mask": tmask, "rope": rot, "reference": self._reference(state, way)}, outputs

    def action_velocity(self, actions_noisy, s_action, cache, time=None) -> torch.Tensor:
        """Action-expert velocity (B, H, A) against a prefill cache; s_action (B,), or `time` =
        its precomputed action time embedding and modulation."""
        rot = cache["rope"][: actions_noisy.shape[1]]
        part, emb = self._action_part(actions_noisy, s_action, rot, time)
        x = part.x
        for i, blk in enumerate(self.blocks):
            mod = blk.action.modulation_of(part.mod)
            x = blk.action.cached_step(x, mod, rot, cache["kv"][i], cache["ctx"][i], cache["text_mask"])
        return self.action_head(x, emb)

    @torch.inference_mode()
    def predict_actions(self, latent0, state, text=None, text_mask=None, noise=None, steps=None,
                        context=None, plan=None, pixels=None) -> torch.Tensor:
        """The deployable path: (B, C, h, w) current latent -> (B, H, A) normalized action chunk.

        Euler from s = 1 to 0 on the shifted schedule (flow.sample_schedule), as flow.euler_sample.
        context / plan: `instruction_context` and `sampling_plan`, precomputed by a caller that
        asks often (the policy); computed here when not given.
        """
        cfg = self.config
        context = context if context is not None else self.instruction_context(text, text_mask)
        B, dev, dt = latent0.shape[0], latent0.device, latent0.dtype
        x = noise if noise is not None else torch.randn(B, cfg.chunk_size, cfg.action_dim, device=dev, dtype=dt)
        if plan is None or (steps is not None and plan["steps"] != steps):
            plan = self.sampling_plan(steps, dt, dev)
        return self.sample_actions(latent0, state, x, context, plan, pixels)

    def sample_actions(self, latent0, state, noise, context: dict, plan: dict, pixels=None) -> torch.Tensor:
        """`predict_actions` with every input given (the initial noise, the instruction context,
        the sampling plan): no random draw and no host sync, so one call is one graph that
        torch.compile captures whole (WAMPolicy(compile=True)). Call it without autograd."""
        self._check_chunk(noise.shape[1])
        cache, _ = self.prefill(latent0, state, context=context, pixels=pixels)
        levels, rot, x = plan["levels"], plan["rope"][: noise.shape[1]], noise
        for i in range(plan["steps"]):
            h = self.action_embed(x)  # (B, H, Da)
            for j, blk in enumerate(self.blocks):
                h = blk.action.cached_step(h, plan["mods"][j][i], rot, cache["kv"][j], cache["ctx"][j], cache["text_mask"])
            x = x + (levels[i + 1] - levels[i]) * self.action_head(h, plan["emb"][i])
        return x if cache["reference"] is None else shift_positions(x, cache["reference"], 1.0)
