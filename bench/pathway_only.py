"""The pixel pathway and its waypoint head trained alone, on their own loss.

    python bench/pathway_only.py DATA.hdf5 [--steps 1500] [--set pixel_film=true] [--threads 2]
    python bench/pathway_only.py DATA.hdf5 --eval B1.hdf5 --set pixel_shift=4   # and on another scene
    python bench/pathway_only.py DATA.hdf5 --lr 2e-3 --seed 1   # what `train.pathway_lr=2e-3` gives the pathway

With `pixel_detach` only the waypoint loss trains the pathway's convolutions, keypoints and head
(model/network/waypoints.py), so they learn the same without the rest of the WAM, in minutes instead of
the WAM's half hour: the quick test of whether a pathway can localise the grasp point on layouts
it never saw. The pathway is the one of the policies in docs/history.md (64 px,
`pixel_widths=[32,64,64]`, shift 2, the head deployed), overridden by `--set` (ModelConfig
fields); trained with `geosem train`'s optimizer (AdamW, betas (0.9, 0.95), weight decay 0.01,
clipping 1.0, batch 64) at a constant `--lr` (default the tiny preset's 5e-4; `geosem train`
decays it by a cosine) on the frames whose grasp is still ahead, of the training episodes of the
same split (10% held out, seed 0). Prints, every 500 steps, the median distance of the predicted
grasp point from the demo's on the held-out frames and the share within 3 cm; with `--eval`, the
same on every grasp-ahead frame of each further dataset (e.g. demos collected on scene b1, which
the pathway never trained on), normalized with the training data's statistics. With `--set
pixel_seg=W` the pathway's own segmentation loss (a labelled arm) is added at weight W, on both
streams, as GeoSemWAM.loss adds it. On a task of several grasps (multi-goal) the held-out error is
also split by the grasp the frame heads for (the first, the second, ...: the holds the gripper
has completed, waypoints.grasp_phases, which `pixel_film_phases` also reads). With `--from-run` of
an RGB-D run (`pixel_depth`), `--drop rgb` or `--drop depth` measures the trained head with one
of its inputs emptied: how much it reads each.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from model.training import data as D  # noqa: E402
from model.training.augment import AugmentSpec, augment_pixels, generator  # noqa: E402
from model.training.recolor import Recolorer  # noqa: E402
from model.network.config import make_config  # noqa: E402
from model.training.overrides import parse_overrides  # noqa: E402
from model.network.pixel_encoder import PixelEncoder, instruction_vector  # noqa: E402
from model.training.wam_data import RECOLOR_DRAWS, calibrate_rig, clause_films, encode_text, phases_of  # noqa: E402
from model.network.cameras import rot6d_matrix  # noqa: E402
from model.network.waypoints import (YAW_WIDTH, WaypointHead, folded_yaw_error, normalize_waypoints,  # noqa: E402
                                     waypoint_targets)

PATHWAY = {"image_size": [64, 64], "aux_size": [32, 64], "pixel_widths": [32, 64, 64], "pixel_shift": 2,
           "pixel_waypoints": 1.0, "pixel_detach": True, "pixel_waypoint_input": True}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lr", type=float, default=5e-4, help="AdamW's learning rate (the tiny preset's 5e-4)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a ModelConfig field")
    ap.add_argument("--augment-color", type=float, default=0.0, help="train.augment_color (model/training/augment.py)")
    ap.add_argument("--augment-color-share", type=float, default=1.0, help="train.augment_color_share")
    ap.add_argument("--augment-conv", type=float, default=0.0, help="train.augment_conv")
    ap.add_argument("--augment-background", type=float, default=0.0,
                    help="train.augment_background (reads the recorded segmentation)")
    ap.add_argument("--augment-background-cells", type=int, default=16, help="train.augment_background_cells")
    ap.add_argument("--augment-background-sharp", type=float, default=0.0, help="train.augment_background_sharp")
    ap.add_argument("--augment-background-camouflage", type=float, default=0.0,
                    help="train.augment_background_camouflage (reads the recorded segmentation)")
    ap.add_argument("--augment-recolor", type=float, default=0.0,
                    help="train.augment_recolor: the stream's objects and instruction recoloured (reads the instance ids)")
    ap.add_argument("--augment-stream", action="store_true",
                    help="train.augment_stream: the augmented copy beside the clean batch, the mean of both losses")
    ap.add_argument("--drop", choices=("rgb", "depth"), default=None,
                    help="with an RGB-D pathway (pixel_depth): measure with the RGB set to grey, or the depth to one value")
    ap.add_argument("--from-run", type=Path, metavar="RUN",
                    help="measure the pathway of a trained run (its EMA weights; --set and --steps ignored)")
    ap.add_argument("--eval", action="append", default=[], type=Path, metavar="DATA",
                    help="also report the error on every grasp-ahead frame of this dataset; repeatable")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    spec = AugmentSpec(args.augment_color, args.augment_color_share, args.augment_conv, args.augment_background,
                       args.augment_background_cells, args.augment_stream, args.augment_background_sharp,
                       args.augment_background_camouflage, args.augment_recolor)
    torch.manual_seed(args.seed)
    if args.from_run:
        from model.training import checkpoint as ckpt

        trained = ckpt.load(args.from_run)
        cfg = ckpt.model_config(trained.config, trained.folder)
        args.steps = 0
    else:
        cfg = make_config("tiny", "geosem", **{**PATHWAY, **parse_overrides(args.set)})

    def load(path, background=False, objects=False, instances=False):
        return D.load_frames([path], require=(), image_size=cfg.image_size, aux_size=cfg.aux_size,
                             load_depth=False, load_seg=False, load_objects=objects, load_background=background,
                             load_instances=instances, load_pixel_depth=cfg.pixel_depth)

    seg_weight = float(cfg.pixel_seg) if not args.from_run else 0.0
    store = load(args.data, spec.background > 0 or seg_weight > 0, seg_weight > 0 or spec.background_camouflage > 0,
                 spec.recolor > 0)
    recolor = Recolorer(store, spec.recolor) if spec.recolor > 0 else None
    train_eps, val_eps = D.split_episodes(store.num_episodes, 0.1, 0)
    norm = D.compute_stats(store, train_eps)
    half = norm.action_center_half()[1][:3]

    def frames_of(store):
        """What `batch` reads from a dataset: (store, episode of each frame, text table, targets,
        grasp phase, ahead)."""
        points, ahead = waypoint_targets(store.actions, store.episode_start, store.episode_length,
                                         rotation=cfg.pixel_waypoint_rot, yaw=cfg.pixel_waypoint_yaw)
        episode = np.repeat(np.arange(store.num_episodes), store.episode_length)
        return (store, episode, encode_text(store.instructions), normalize_waypoints(points, *norm.action_center_half()),
                phases_of(store, cfg), ahead)

    def film_vector(tokens, mask, film=None):
        """What the FiLM-conditioned pathway reads: the tokens' mean, or (pixel_film_phases) the
        given clause vectors (B, Dt)."""
        if not cfg.pixel_film:
            return None
        return torch.from_numpy(film) if film is not None else instruction_vector(tokens, mask)

    def batch(frames, source=None):
        st, episode, text, way, phases, ahead = source or train_source
        instr = st.episode_instruction[episode[frames]]
        k = np.minimum(phases[frames], max(cfg.pixel_film_phases - 1, 0))
        film = films_of(st)[instr, k] if cfg.pixel_film_phases else None
        vec = film_vector(torch.from_numpy(text.tokens[instr]).float(), torch.from_numpy(text.mask[instr]), film)
        pixels = torch.from_numpy(st.pathway_pixels(frames))  # with pixel_depth, the depth channel last
        if cfg.pixel_depth and args.drop == "rgb":
            pixels[:, :3] = 0.5
        elif cfg.pixel_depth and args.drop == "depth":  # one value everywhere: the training frames' mean
            pixels[:, 3:] = float(store.pixel_depth.mean())
        back = torch.from_numpy(st.background[frames]) if st.background is not None else None
        state = torch.from_numpy(norm.normalize_state(st.state[frames]))  # what pixel_waypoint_rays reads
        classes = (torch.from_numpy(np.where(st.background[frames], 0, np.where(st.objects[frames], 1, 2)))
                   if st.objects is not None else None)  # pixel_seg's classes, as data.assemble_batch builds them
        objects = torch.from_numpy(st.objects[frames]) if st.objects is not None else None
        return (pixels, vec, torch.from_numpy(way[frames]).float(), torch.from_numpy(ahead[frames]), back, state, classes,
                objects)

    def grasp_errors(frames, source=None):
        """The grasp point's distances (m) and, with pixel_waypoint_rot, the angles (degrees)
        between the predicted and the demo's orientation at the place point (else None); with
        pixel_waypoint_yaw, a third: the folded grasp yaw's error (degrees, modulo a quarter turn)."""
        errs, angles, yaws = [], [], []
        centre, scale = (torch.from_numpy(x[3:9]).float() for x in norm.action_center_half())
        with torch.no_grad():
            for i in range(0, len(frames), 256):
                pixels, vec, target, _, _, state, _, _ = batch(frames[i: i + 256], source)
                pred = enc.encode(pixels, instruction=vec, state=state)[2]
                errs.append(np.linalg.norm((pred - target)[:, :3].numpy() * half, axis=-1))
                if cfg.pixel_waypoint_rot:
                    r = [rot6d_matrix(x[:, 6:12] * scale + centre) for x in (pred, target)]
                    cos = ((r[0].transpose(-1, -2) @ r[1]).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
                    angles.append(torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).numpy())
                if cfg.pixel_waypoint_yaw:
                    yaws.append(folded_yaw_error(pred[:, -YAW_WIDTH:].numpy(), target[:, -YAW_WIDTH:].numpy()))
        return (np.concatenate(errs), np.concatenate(angles) if angles else None,
                np.concatenate(yaws) if yaws else None)

    film_tables: dict[int, np.ndarray] = {}

    def films_of(st):
        """(I, P, Dt) the clause vectors of a dataset's instructions, what `geosem train` batches carry."""
        if id(st) not in film_tables:
            film_tables[id(st)] = clause_films(st, cfg)
        return film_tables[id(st)]

    train_source = frames_of(store)
    phase = train_source[4]
    ahead = train_source[-1]
    others = [(path.stem, frames_of(load(path))) for path in args.eval]
    train, val = (f[ahead[f, 0]] for f in (store.frames_of(train_eps), store.frames_of(val_eps)))
    enc = PixelEncoder(cfg)
    if enc.rig is not None:  # pixel_waypoint_rays: calibrated as `geosem train` calibrates it
        calibrate_rig(enc.rig, args.data, cfg, norm)
    if args.from_run:
        prefix = "pixel_encoder."
        enc.load_state_dict({k[len(prefix):]: v for k, v in trained.model.items() if k.startswith(prefix)})
    opt = torch.optim.AdamW(enc.parameters(), lr=args.lr, betas=(0.9, 0.95), weight_decay=0.01)
    rng = np.random.default_rng(args.seed)
    print(f"{len(train_eps)} training / {len(val_eps)} held-out episodes, {len(train)} / {len(val)} frames; "
          f"lr {args.lr:g}, overrides {args.set or 'none'}, {spec}")
    t0 = time.perf_counter()
    def report(val):
        enc.eval()
        e, a, y = grasp_errors(val)
        line = f"held-out grasp error median {100 * np.median(e):.2f} cm, {100 * np.mean(e < 0.03):.0f}% within 3 cm"
        k = phase[val]
        if k.max() > 0:  # several grasps per episode: the error per grasp the frame heads for
            line += " (" + ", ".join(f"grasp {i + 1}: {100 * np.median(e[k == i]):.2f} cm"
                                     for i in range(k.max() + 1) if (k == i).any()) + ")"
        if a is not None:
            line += f", orientation at the place point {np.median(a):.1f} deg ({100 * np.mean(a < 30):.0f}% within 30)"
        if y is not None:
            line += f", grasp yaw {np.median(y):.1f} deg off ({100 * np.mean(y < 10):.0f}% within 10)"
        for name, source in others:
            e = grasp_errors(np.flatnonzero(source[-1][:, 0]), source)[0]
            line += f"; {name} {100 * np.median(e):.2f} cm, {100 * np.mean(e < 0.03):.0f}%"
        return line

    if args.from_run:
        print(f"{args.from_run}: {report(val)}", flush=True)
    for step in range(1, args.steps + 1):
        enc.train()
        frames = rng.choice(train, args.batch_size)
        pixels, vec, target, mask, back, state, classes, objects = batch(frames)
        source, vec_aug = pixels, vec
        if recolor is not None:  # the stream's source recoloured, with its permuted instructions (recolor.py)
            eps = train_source[1][frames]
            texts = [store.instructions[i] for i in store.episode_instruction[eps]]
            k = np.minimum(phase[frames], max(cfg.pixel_film_phases - 1, 0))
            rc, tokens, tmask, film = recolor(pixels.numpy(), frames, eps, texts, generator(args.seed, step, tag=RECOLOR_DRAWS),
                                                k if cfg.pixel_film_phases else None)
            source = torch.from_numpy(rc)
            vec_aug = film_vector(torch.from_numpy(tokens), torch.from_numpy(tmask), film)
        aug = augment_pixels(source, spec, args.seed, step, len(cfg.cameras), back, objects) if spec.active else source
        seg_losses = [{}, {}]
        seg = classes if seg_weight > 0 else None
        loss = WaypointHead.prediction_loss(enc.encode(aug, instruction=vec_aug, state=state, seg=seg, losses=seg_losses[0])[2],
                                            target, mask)
        if spec.stream:  # the clean batch beside its augmented copy (SVEA)
            clean = enc.encode(pixels, instruction=vec, state=state, seg=seg, losses=seg_losses[1])[2]
            loss = 0.5 * (loss + WaypointHead.prediction_loss(clean, target, mask))
        pseg = [d["pixel_seg"] for d in seg_losses if d]
        if pseg:  # the mean over the streams, as GeoSemWAM.loss takes it
            loss = loss + seg_weight * torch.stack(pseg).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(enc.parameters(), 1.0)
        opt.step()
        if step % 500 == 0 or step == args.steps:
            print(f"step {step}: training loss {loss.item():.4f}, {report(val)} ({time.perf_counter() - t0:.0f} s)",
                  flush=True)


if __name__ == "__main__":
    main()
