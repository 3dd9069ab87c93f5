"""WAMPolicy: a trained checkpoint behind the policy protocol (geosem_common/policy.py).

    policy = WAMPolicy("runs/geosem")           # run folder, step folder or export folder
    policy.reset()
    chunk = policy.act(observation)             # (H, ACTION_DIM) float32, the whole chunk
    full = policy.predict_chunk(observation)    # (H, ACTION_DIM), the whole predicted chunk
    policy.last_latency_s                       # seconds inside the last act / predict_chunk
    policy.last_aux                             # {"depth": (K, Ho, Wo) m, "seg": (K, Ho, Wo)} or None
    policy.grasp_point(observation)             # (3,) m, the waypoint head's grasp point (a pathway model)
    WAMPolicy("runs/geosem", compile=True)      # the same numbers through torch.compile (inductor)
    WAMPolicy("runs/geosem", grasp_hold=0.04)   # the grasp point held once the TCP is within 4 cm of it
    WAMPolicy("runs/geosem", grasp_hold=0.06, grasp_hold_from=0.15)  # held at 6 cm: the median since 15 cm

One call: mosaic the cameras (model.network.preprocess, as in training), encode with the frozen
autoencoder and normalize the latent, normalize the state, look up the cached instruction
states, run GeoSemWAM.predict_actions (video expert once with K/V cache, then Euler steps on
the action tokens), unnormalize to the schema's action convention.

compile=True runs the encoder and the sampling loop (GeoSemWAM.sample_actions) as inductor graphs
(about 2x faster on the CPU, the same numbers within float rounding). They are compiled at construction
on a blank observation (`compile_s` holds the seconds it took; inductor caches the code on disk,
so a later process with the same model shapes takes a fraction of it); the instruction length is
a symbolic dimension, so a new instruction does not compile again.

grasp_hold = r (m; 0 = off, a pathway model with a waypoint input): once the TCP comes within r
horizontally of the head's grasp point with the gripper open, that grasp point is held, in place of
the head's, for every input it feeds (the waypoint token, `pixel_relative`'s reference,
`state_height`), until the gripper closes; the next grasp phase starts from the head again. As the
arm comes in, it hides the object from the third camera and the wrist camera sees mostly the
mat: on a mat the head never saw, its point drifts by centimetres on the way (docs/history.md,
"`grounded-sharp` at a second seed, and holding the grasp point").

grasp_hold_from = f (m, > grasp_hold; 0 = off): the point held is not the head's at that moment but
the per-coordinate median of the head's points over every call since the TCP came within f of
them (the current one included): the approach from f to grasp_hold, before the arm hides the
object, votes, so one frame's jump neither starts nor ends the hold.

The auxiliary heads' future depth / segmentation are not on this path; `last_aux` computes them
for the last observation when it is read (deploy-sim shows them), and only when the checkpoint
still has its heads (a step folder; an export has none).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from geosem_common import schema
from geosem_common.policy import check_grasp_hold_from
from model.training import checkpoint as ckpt
from model.network.autoencoder import ImageAutoencoder
from model.training.data import NormStats
from model.network.dpt import dense_predictions
from model.network.preprocess import observation_depth, observation_mosaic
from model.network.text import TextEncoder
from model.network.wam import GeoSemWAM
from model.network.waypoints import OPENING_OPEN, GraspPhase

class WAMPolicy:
    modalities = ("rgb",)  # what act() reads of the images (geosem_common/policy.py): the cameras' RGB

    def __init__(self, path, device: str = "cpu", steps: int | None = None, seed: int | None = None,
                 compile: bool = False, grasp_hold: float = 0.0, grasp_hold_from: float = 0.0):
        self.path = str(path)
        self.device = torch.device(device)
        loaded = ckpt.load(Path(path), map_location="cpu")
        self.folder = loaded.folder
        self.config = loaded.config
        self.model_cfg = ckpt.model_config(loaded.config, loaded.folder)
        ckpt.check_layout(loaded.config, self.model_cfg.cameras, self.model_cfg.action_dim, self.model_cfg.state_dim)
        self.suite = schema.SUITES[self.model_cfg.suite]  # the action and state it was trained on
        if self.model_cfg.pixel_depth:  # an RGB-D pathway reads the cameras' depth too
            self.modalities = ("rgb", "depth")
        self.model, self.has_aux = _build_model(self.model_cfg, loaded.model, loaded.folder)
        self.model.to(self.device).eval()
        self.autoencoder = _build_autoencoder(self.model_cfg, loaded.autoencoder, loaded.folder).to(self.device).eval()
        self.stats = NormStats.from_dict(loaded.stats)
        self.chunk_size = int(self.model_cfg.chunk_size)
        self.steps = steps
        self.variant = loaded.config.get("variant", self.model_cfg.variant)
        self.preset = loaded.config.get("preset", self.model_cfg.preset)
        self.step = ckpt.step_of(loaded.folder)
        layout = loaded.config.get("layout", {})
        self.resolution = int(layout.get("resolution", self.model_cfg.image_size)[0])
        self.cameras = tuple(self.model_cfg.cameras)
        # seeded noise makes a deployed policy reproducible; None draws from torch's global RNG
        self._gen = torch.Generator(device=self.device).manual_seed(seed) if seed is not None else None
        # loaded here, not on the first act(), so the first chunk's latency is like the others'
        self._text_encoder = TextEncoder(device=self.device)
        self._text: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        # What depends on the instruction alone, or on the schedule alone, computed once: the
        # weights are frozen, so these are constants of the deployed model.
        self._contexts: dict[str, dict] = {}
        # pixel_film_phases: the holds completed so far this episode, from the observed gripper opening
        self._phase = GraspPhase()
        self._films: dict[str, torch.Tensor] = {}  # instruction -> (1, phases, Dt) its clause vectors
        self._plan: dict | None = None
        self._last_inputs: dict | None = None
        self._last_aux: dict | None = None
        self.last_latency_s: float | None = None
        self._encode, self._sample = self.autoencoder.encode_normalized, self.model.sample_actions
        self.compile_s: float | None = None  # seconds the construction spent compiling (compile=True)
        self.grasp_hold = float(grasp_hold)
        self._held: torch.Tensor | None = None  # (3,) the normalized grasp point held (grasp_hold)
        self._head_way: torch.Tensor | None = None  # (B, W) the head's own output in the last call
        self.grasp_hold_from = float(grasp_hold_from)
        self._approach: list[torch.Tensor] = []  # (3,) the head's points since the TCP came within grasp_hold_from
        check_grasp_hold_from(self.grasp_hold, self.grasp_hold_from)
        if self.grasp_hold:
            self._hook_grasp_hold(compile)
        if compile:
            self._compile()

    # -- the protocol ------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Forget the last episode; a seed re-seeds the action noise, so an episode replays
        identically whichever worker runs it and whatever ran before it."""
        self._last_inputs = None
        self._last_aux = None
        self._phase.reset()
        self._held, self._head_way, self._approach = None, None, []
        if seed is not None:
            self._gen = torch.Generator(device=self.device).manual_seed(int(seed))

    def act(self, observation: dict) -> np.ndarray:
        return self.predict_chunk(observation)

    @torch.no_grad()
    def predict_chunk(self, observation: dict, noise: torch.Tensor | None = None) -> np.ndarray:
        """The whole predicted chunk (H, ACTION_DIM) float32 in the schema's action convention.

        noise: (1, H, ACTION_DIM) initial action noise; None draws it (seeded when seed was given).
        """
        t0 = time.perf_counter()
        inputs = self.encode_observation(observation)
        if noise is None:  # seeded, or (generator None) torch's global RNG
            noise = torch.randn((1, self.chunk_size, self.model_cfg.action_dim), generator=self._gen, device=self.device)
        if self._plan is None:
            self._plan = self.model.sampling_plan(self.steps, inputs["latent0"].dtype, self.device)
        with torch.inference_mode():
            pred = self._sample(inputs["latent0"], inputs["state"], noise, inputs["context"], self._plan,
                                inputs["pixels"])  # (1, H, A) normalized
        chunk = self.stats.unnormalize_actions(pred[0].float().cpu().numpy())  # (H, A)
        self._last_inputs, self._last_aux = inputs, None
        if self.grasp_hold:
            self._update_grasp_hold(observation)
        self.last_latency_s = time.perf_counter() - t0
        return chunk.astype(np.float32)

    # -- pieces --------------------------------------------------------------------------------
    def encode_observation(self, observation: dict) -> dict[str, torch.Tensor]:
        """Observation -> the network's inputs: latent0 (1, C, h, w), state (1, S), text, text_mask,
        the instruction's cross-attention context (GeoSemWAM.instruction_context) and pixels
        (1, 3, H, nW), the mosaic (with pixel_depth (1, 4, H, nW), its depth channel last), for a
        model with a pixel pathway (else None)."""
        missing = [k for k in self.suite.state_keys if k not in observation]
        if missing or "instruction" not in observation:
            raise KeyError(f"observation lacks {missing + ([] if 'instruction' in observation else ['instruction'])}")
        img = observation_mosaic(observation, size=self.model_cfg.image_size, cameras=self.cameras).to(self.device)
        with torch.inference_mode():
            latent0 = self._encode(img)  # (1, C, h, w); img (1, 3, H, nW)
        state = self.stats.normalize_state(schema.state_vector(observation, self.suite.state_keys))[None]  # (1, S)
        instruction = str(observation["instruction"])
        text, mask = self.instruction_states(instruction)
        if instruction not in self._contexts:
            self._contexts[instruction] = self.model.instruction_context(text, mask)
        context = self._contexts[instruction]
        phases = self.model_cfg.pixel_film_phases
        if phases:  # the pathway's FiLM vector: the clause of this episode's grasp phase
            phase = min(self._phase.update(float(np.asarray(observation["gripper_opening"]).reshape(-1)[0])), phases - 1)
            if instruction not in self._films:
                self._films[instruction] = self._text_encoder.clause_vectors([instruction], phases).to(self.device)
            context = {**context, "instruction": self._films[instruction][:, phase]}
        pixels = img if self.model.pixel_encoder is not None else None
        if self.model_cfg.pixel_depth:  # (1, 4, H, nW): the pathway's depth channel last
            pixels = torch.cat([img, observation_depth(observation, self.model_cfg.image_size, self.cameras).to(img)], 1)
        return {"latent0": latent0, "state": torch.from_numpy(state).to(self.device), "text": text, "text_mask": mask,
                "context": context, "pixels": pixels}

    def grasp_point(self, observation: dict) -> np.ndarray:
        """(3,) metres: the waypoint head's grasp point for this observation, in the action
        convention's frame (a diagnostic beside act: the benches read where the head puts it)."""
        inputs = self.encode_observation(observation)
        with torch.inference_mode():
            way = self.model.predict_waypoints(inputs["pixels"], inputs["context"]["instruction"], inputs["state"])
        return self._grasp_metres(way)

    def _grasp_metres(self, way: torch.Tensor) -> np.ndarray:
        """(B, W) the head's normalized output -> (3,) the first sample's grasp point in metres."""
        centre, half = self.stats.action_center_half()
        return way[0, :3].float().cpu().numpy() * half[:3] + centre[:3]

    def _hook_grasp_hold(self, compile: bool) -> None:
        """grasp_hold: the waypoint head's output passes through a hook that puts the held grasp
        point in place of the head's."""
        if self.grasp_hold < 0:
            raise ValueError(f"grasp_hold must be >= 0 m, got {self.grasp_hold}")
        if not self.model_cfg.pixel_waypoint_input:  # which implies the head (model/network/pixel_options.py)
            raise ValueError("grasp_hold needs a pixel pathway whose waypoint head feeds the experts (pixel_waypoint_input)")
        if compile:
            raise ValueError("grasp_hold changes the graph between calls: it runs without compile")

        def hold(module, args, way):
            self._head_way = way.detach().clone()
            if self._held is None:
                return way
            way = way.clone()
            way[:, :3] = self._held.to(way)
            return way

        self.model.waypoints().register_forward_hook(hold)

    def _update_grasp_hold(self, observation: dict) -> None:
        """After a call: release the held point once the gripper closes; hold the head's point (with
        grasp_hold_from, the median of its points on the approach) once the TCP is within
        grasp_hold of it horizontally with the gripper open."""
        opening = float(np.asarray(observation["gripper_opening"]).reshape(-1)[0])
        if opening < OPENING_OPEN:
            self._held, self._approach = None, []
        elif self._held is None and self._head_way is not None:
            grasp, point = self._grasp_metres(self._head_way), self._head_way[0, :3].clone()
            tcp = np.asarray(observation["ee_pos"], np.float64).reshape(-1)[:3]
            near = float(np.hypot(*(grasp[:2] - tcp[:2])))
            if near < self.grasp_hold_from:
                self._approach.append(point)
            if near < self.grasp_hold:
                self._held = torch.stack(self._approach).median(0).values if self._approach else point
                self._approach = []

    def instruction_states(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        """(1, L, Dt), (1, L) token states of an instruction, encoded once and cached."""
        if instruction not in self._text:
            states, mask = self._text_encoder([instruction])
            self._text[instruction] = (states.to(self.device), mask.to(self.device))
        return self._text[instruction]

    def _compile(self) -> None:
        """Compile the encoder and the sampling loop, then run them once on a blank observation
        (compile_s), so that the first real chunk is as fast as the others."""
        # On the CPU, a C++ wrapper calls the kernels instead of Python: 2.1x eager against 1.8x
        # with the Python one (tiny, 96 px, 1 thread; docs/model.md), for a longer first compile.
        options = {"cpp_wrapper": True} if self.device.type == "cpu" else {}
        self._encode = torch.compile(self.autoencoder.encode_normalized, dynamic=False, options=options)
        self._sample = torch.compile(self.model.sample_actions, dynamic=False, options=options)
        h, w = self.model_cfg.image_size
        blank = {f"{c}_rgb": np.zeros((h, w, 3), np.uint8) for c in self.cameras}
        blank.update({k: np.zeros(n, np.float32) for k, n in self.suite.state_dims}, instruction=_BLANK_INSTRUCTION)
        t0 = time.perf_counter()
        inputs = self.encode_observation(blank)
        for kv in inputs["context"]["kv"]:  # the instruction's length varies: one graph for all
            for k, v in kv.values():
                torch._dynamo.mark_dynamic(k, 2), torch._dynamo.mark_dynamic(v, 2)
        self.predict_chunk(blank, noise=torch.zeros(1, self.chunk_size, self.model_cfg.action_dim, device=self.device))
        self.compile_s = time.perf_counter() - t0
        self._contexts.pop(_BLANK_INSTRUCTION, None), self._text.pop(_BLANK_INSTRUCTION, None)
        self._last_inputs, self.last_latency_s = None, None
        self._phase.reset()

    @property
    def last_aux(self) -> dict | None:
        """Future depth (m) and class maps the heads predict for the last observation, or None."""
        if not self.has_aux or self._last_inputs is None:
            return None
        if self._last_aux is None:
            self._last_aux = self.imagine_dense(self._last_inputs)
        return self._last_aux

    @torch.no_grad()
    def imagine_dense(self, inputs: dict) -> dict | None:
        """Imagine the K future latents (joint video + action denoising, the reference's slower
        mode), then decode the heads on them: {"depth": (K, Ho, Wo) m, "seg": (K, Ho, Wo)}."""
        if self.model.video_head is None:
            return None
        args = (inputs["latent0"], inputs["state"], inputs["text"], inputs["text_mask"])
        future = self.model.imagine(*args, steps=self.steps, pixels=inputs["pixels"])["latents"]  # (1, K, C, h, w)
        out = dense_predictions(self.model, args[0], future, *args[1:], pixels=inputs["pixels"])
        return {k: v[0].cpu().numpy() for k, v in out.items()}


# --------------------------------------------------------------------------------------------
_BLANK_INSTRUCTION = "pick up the cube"  # compiles the graph (any instruction of >= 2 tokens would do)


def _build_model(cfg, state_dict: dict, folder: Path):
    """The network with exactly the checkpoint's tensors; an export (no heads) loads fine."""
    model = GeoSemWAM(cfg)
    has_aux = any(k.startswith("dense.") for k in state_dict)  # the dense heads (not the waypoint head)
    result = model.load_state_dict(state_dict, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(model.training_only_prefixes)]
    if missing or result.unexpected_keys:
        raise ckpt.CheckpointError(
            f"{folder}/model.safetensors does not fit its config ({len(missing)} missing, "
            f"{len(result.unexpected_keys)} unexpected tensors, e.g. {(missing + result.unexpected_keys)[:2]})"
        )
    return model, has_aux


def _build_autoencoder(cfg, state_dict: dict, folder: Path):
    ae = ImageAutoencoder(cfg.autoencoder)
    try:
        ae.load_state_dict(state_dict)
    except RuntimeError as e:
        raise ckpt.CheckpointError(f"{folder}/autoencoder.safetensors does not fit its config ({str(e)[:120]})") from None
    return ae.requires_grad_(False)
