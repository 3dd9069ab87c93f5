"""Does the latent autoencoder keep the small objects the policy must reach?

    python bench/ae_object_error.py RUN_DIR DATA.hdf5 [--frames 64]

Encodes and decodes first frames of the dataset's episodes with the checkpoint's frozen
autoencoder and prints the mean absolute reconstruction error (RGB in [0, 1]) over the whole
mosaic and over the pixels of the graspable objects (cube, cylinder, ball, cup; from the
recorded segmentation), per camera. A ratio far above 1 means the latent erases the objects, so
no policy built on it can localise them. It needs a run whose stage 1 has finished (its RUN/autoencoder.safetensors), or a checkpoint
folder, so `make bench` leaves it out.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="run folder or export of a trained checkpoint")
    p.add_argument("data", help="dataset (.hdf5) at the checkpoint's resolution")
    p.add_argument("--frames", type=int, default=64, help="episodes to read (first frame of each)")
    a = p.parse_args(argv)

    import h5py
    import numpy as np
    import torch

    from pathlib import Path

    from geosem_common.schema import CLASS_NAMES, OBJECT_CLASSES, validate
    from model.training import checkpoint as ckpt
    from model.training.autoencoder_stage import load_autoencoder
    from model.network.preprocess import observation_mosaic

    # the run's frozen stage 1 (RUN/autoencoder.safetensors exists as soon as stage 1 is done),
    # or the autoencoder of a step or export folder: both files have the same name
    folder = Path(a.run)
    model_cfg = ckpt.model_config(ckpt.read_config(folder), folder)
    ae = load_autoencoder(folder, model_cfg, "cpu")
    if ae is None:
        raise SystemExit(f"{folder} has no autoencoder.safetensors: its stage 1 has not finished")
    ae.eval()
    size, cams = model_cfg.image_size, tuple(model_cfg.cameras)
    obj_ids = [CLASS_NAMES.index(c) for c in OBJECT_CLASSES]
    err_all, err_obj, obj_px = ({c: [] for c in cams} for _ in range(3))
    demos = validate(a.data).episodes[: a.frames]  # sorted by demo index
    with h5py.File(a.data, "r") as f:
        for name in demos:
            obs = {k: v[0] for k, v in f["data"][name]["obs"].items()}
            x = observation_mosaic(obs, size=size, cameras=cams)  # (1, 3, H, nW) in [0, 1]
            with torch.no_grad():
                y = ae.decode(ae.encode(x)).clamp(0, 1)
            err = (y - x).abs().mean(1)[0].numpy()  # (H, nW)
            width = err.shape[1] // len(cams)
            for i, cam in enumerate(cams):
                e = err[:, i * width:(i + 1) * width]
                seg = obs[f"{cam}_seg"]
                if seg.shape != e.shape:  # the dataset is at another resolution than the model input
                    raise SystemExit(f"{a.data} is {seg.shape[0]} px but the checkpoint takes {e.shape[0]} px")
                mask = np.isin(seg, obj_ids)
                err_all[cam].append(e.mean())
                obj_px[cam].append(mask.sum())
                if mask.any():
                    err_obj[cam].append(e[mask].mean())
    print(f"{a.run}: {len(demos)} first frames of {a.data}")
    print(f"{'camera':8} {'all pixels':>11} {'object pixels':>14} {'ratio':>6} {'object px/frame':>16}")
    for cam in cams:
        ea, eo = float(np.mean(err_all[cam])), float(np.mean(err_obj[cam])) if err_obj[cam] else float("nan")
        print(f"{cam:8} {ea:11.3f} {eo:14.3f} {eo / ea:6.1f} {np.mean(obj_px[cam]):16.1f}")


if __name__ == "__main__":
    main()
