"""The cross-attention context of both experts: the instruction's tokens, then the observation's.

    ctx_v, ctx_a, mask = model._text_contexts(text, text_mask, state, pixel_tokens)   # the joint pass
    context = model.instruction_context(text, text_mask)    # once per instruction (deployable path)
    context = model._with_observation(context, state, pixel_tokens)                   # once per observation

After the instruction's MiniLM token states come the observation's own tokens: the robot state
(ModelConfig.state_input "context", the reference code's path) and, with the pixel pathway
(ModelConfig.pixel_widths, ours), its tokens per camera (and of the predicted waypoints, with
pixel_waypoint_input). Every block's cross-attention of both experts reads them. K/V are per
token, so the instruction's stay cached while the observation's are computed per call.

A mixin of GeoSemWAM (it uses the model's state_embed, pixel_encoder, video_text, action_text
and blocks), so that parameter names stay those of the model. `_reference` and `_expert_state`
are what the predicted waypoint changes in what the experts read (pixel_relative, state_height).
"""

from __future__ import annotations

import torch

from .pixel_encoder import instruction_vector
from .waypoints import action_reference


class ContextMixin:
    def _observation_context(self, state, pixel_tokens=None) -> torch.Tensor | None:
        """The observation's own context tokens (B, n, Dt), read after the instruction's: the state
        (state_input "context", as the reference code) and the pixel pathway's keypoint tokens
        (`pixel_tokens`, computed by the caller: the pathway may need the instruction)."""
        tokens = []
        if self.config.state_input == "context":
            tokens.append(self.state_embed(state)[:, None])  # (B, 1, Dt)
        if self.pixel_encoder is not None:
            if pixel_tokens is None:
                raise ValueError("the pixel pathway's tokens must be computed by the caller")
            tokens.append(pixel_tokens.to(state.dtype))  # (B, n_cameras (+ 1), Dt)
        return torch.cat(tokens, dim=1) if tokens else None

    def _text_contexts(self, text, text_mask, state=None, pixel_tokens=None):
        """Text states projected to each expert, and the key-padding mask (B, 1, 1, L) of the
        cross-attention (always passed: deciding to drop it would need a host sync). The
        observation's context tokens (state, pixels) are appended to the text first."""
        obs = self._observation_context(state, pixel_tokens)
        if obs is not None:
            text = torch.cat([text, obs.to(text.dtype)], dim=1)  # (B, L + n, Dt)
            text_mask = torch.cat([text_mask.bool(), text_mask.new_ones(obs.shape[:2], dtype=torch.bool)], 1)
        return self.video_text(text), self.action_text(text), text_mask[:, None, None, :].bool()

    def _context_kv(self, ctx_v, ctx_a) -> list[dict]:
        """Every block's cross-attention keys and values of both experts."""
        return [{"video": blk.video.context_kv(ctx_v), "action": blk.action.context_kv(ctx_a)} for blk in self.blocks]

    def instruction_vector(self, text, text_mask, film=None) -> torch.Tensor | None:
        """The sentence vector (B, Dt) the FiLM-conditioned pixel pathway reads (pixel_film), the
        mean of the unpadded token states; None without pixel_film. With pixel_film_phases, `film`:
        the vector of each sample's clause for its grasp phase (TextEncoder.clause_vectors), which
        the caller gives (the batch's "film", the policy's); the analysis passes that do not carry
        it (the dense heads' validation, imagine) read the whole sentence's mean instead."""
        if not self.config.pixel_film:
            return None
        return film if film is not None and self.config.pixel_film_phases else instruction_vector(text, text_mask)

    @torch.no_grad()
    def instruction_context(self, text, text_mask) -> dict:
        """What the deployable path computes from the instruction alone, once per instruction:
        both experts' per-block cross-attention keys and values of the instruction tokens, their
        key-padding mask (B, 1, 1, L) and the `instruction_vector` (None without pixel_film; with
        pixel_film_phases, the whole sentence's, which the policy replaces by its phase's clause)."""
        kv = self._context_kv(self.video_text(text), self.action_text(text))
        # Nothing padded (one instruction): no key-padding mask at all, which halves the cost
        # of the small cross-attentions (measured); the check is once per instruction.
        mask = None if bool(text_mask.all()) else text_mask[:, None, None, :].bool()
        return {"kv": kv, "text_mask": mask, "instruction": self.instruction_vector(text, text_mask)}

    def _with_observation(self, context: dict, state, pixel_tokens=None) -> dict:
        """The instruction context completed with this observation's context tokens (state,
        pixels): the projections and K/V are per token, so the instruction's stay cached."""
        obs = self._observation_context(state, pixel_tokens)
        if obs is None:
            return context
        sv, sa = self.video_text(obs), self.action_text(obs)  # (B, n, Dv), (B, n, Da)

        def cat(a, b):
            return torch.cat([a[0], b[0]], dim=2), torch.cat([a[1], b[1]], dim=2)  # (B, nh, L + n, hd)

        kv = [{"video": cat(c["video"], blk.video.context_kv(sv)), "action": cat(c["action"], blk.action.context_kv(sa))}
              for blk, c in zip(self.blocks, context["kv"])]
        m = context["text_mask"]
        return {"kv": kv, "text_mask": None if m is None else torch.cat([m, m.new_ones(*m.shape[:-1], obs.shape[1])], -1),
                "instruction": context.get("instruction")}

    def _reference(self, state, way) -> torch.Tensor | None:
        """pixel_relative: (B, 3) the predicted waypoint (`way`, the head's (B, 6)) the chunk's
        positions are relative to (model/network/waypoints.py), without gradient; else None."""
        if not self.config.pixel_relative:
            return None
        return action_reference(way.detach(), state[:, self.config.gripper_column])

    def _expert_state(self, state, way) -> torch.Tensor:
        """The state the experts read: `state` itself, or with state_height "waypoint" its TCP
        height replaced by the height above the predicted reference point (`action_reference`
        of the head's (B, 6) `way`, without gradient), in the state's own scale, through the
        calibrated rig's normalizations (metres = normalized * half + centre)."""
        if self.config.state_height == "absolute" or way is None:
            return state
        rig, z = self.pixel_encoder.rig, self.config.tcp_columns[2]
        ref = action_reference(way.detach(), state[:, self.config.gripper_column])  # (B, 3) normalized
        ref_z = ref[:, 2].to(rig.position_half.dtype) * rig.position_half[2] + rig.position_center[2]
        tcp_z = state[:, z].to(rig.state_half.dtype) * rig.state_half[z] + rig.state_center[z]
        out = state.clone()
        out[:, z] = ((tcp_z - ref_z) / rig.state_half[z]).to(state.dtype)
        return out
