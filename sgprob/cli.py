"""The ``sgprob`` command line (contract: ``shared/spec/formats.md``, section *Command line*).

Each verb is a small function that parses nothing itself: ``argparse`` turns the command line into
arguments, the verb calls the library and prints a one-line summary. Every error about the user's
input is an :class:`~sgprob.errors.SgprobError`; :func:`main` prints it on one line and exits 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from sgprob.errors import InputError, SgprobError

EXIT_INPUT_ERROR = 2
OBSERVATION_FPS = 30.0  # the paper's video rate; simulate subsamples mocap down to it by default


# The spec's --frames are frame indices at the CMU capture rate, whatever the file's own rate.
CAPTURE_FPS = 120.0


def _frame_range(text: str | None, motion) -> tuple[int, int]:
    """``--frames START:STOP`` (120 fps indices; ``"80:"`` runs to the end) -> the file's frames ``start:stop``.

    On a file at another rate (GPmat's 30 fps sequences) the range keeps the same times: the file's frames whose
    120 fps index lies in ``[START, STOP)``. A range outside the motion is an InputError, as it is for ``train``
    (``simulate`` would otherwise slice it silently to the frames there are)."""
    if text is None:
        return 0, motion.n_frames
    start, sep, stop = text.partition(":")
    try:
        if not sep:
            raise ValueError
        start, stop = int(start or 0), (int(stop) if stop else None)
    except ValueError:
        raise InputError(f"--frames must look like START:STOP, got {text!r}") from None
    ratio = motion.fps / CAPTURE_FPS
    first = math.ceil(start * ratio - 1e-9)
    last = motion.n_frames if stop is None else math.ceil(stop * ratio - 1e-9)
    at = "" if ratio == 1 else f" (frames {first}:{last} of this {motion.fps:g} fps file)"
    if not (0 <= first and last <= motion.n_frames):
        raise InputError(f"--frames {text} (120 fps indices){at} are outside the motion's "
                         f"{motion.n_frames / ratio:g} frames at 120 fps")
    if first >= last:
        raise InputError(f"--frames {text} (120 fps indices){at} select no frame")
    return first, last


def _add_motion_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_argument_group("motion (one of)")
    source.add_argument("--bvh", type=Path, help="BVH file")
    source.add_argument("--asf", type=Path, help="ASF skeleton (with --amc)")
    source.add_argument("--amc", type=Path, help="AMC motion (with --asf)")
    source.add_argument("--trial", help="CMU trial id found via SGPROB_DATA_DIR/cache/download, e.g. 35_01 or golf")
    parser.add_argument("--frames", help="START:STOP frame range, as frame indices at 120 fps (the CMU capture rate; "
                                         "on a 30 fps file frame k is index 4k)")


def _load_motion(args: argparse.Namespace):
    from sgprob.mocap import load_motion

    given = [name for name in ("bvh", "asf", "trial") if getattr(args, name) is not None]
    if len(given) != 1:
        raise InputError("give exactly one motion source: --bvh FILE, --asf FILE --amc FILE, or --trial ID")
    if args.trial is not None:
        from sgprob.data import load_trial

        return load_trial(args.trial)
    if args.asf is not None and args.amc is None:
        raise InputError("--asf needs --amc")
    return load_motion(asf=args.asf, amc=args.amc, bvh=args.bvh)


def _progress(args: argparse.Namespace) -> bool:
    return not getattr(args, "quiet", False) and sys.stderr.isatty()


def cmd_train(args: argparse.Namespace) -> str:
    from sgprob.models import save_model
    from sgprob.training import train_prior

    motion = _load_motion(args)
    start, stop = _frame_range(args.frames, motion)
    bundle = train_prior(
        motion,
        start=start,
        stop=stop,
        n_poses=args.poses,
        kind=args.kind,
        latent_dim=args.latent_dim,
        active_set=args.active_set,
        rng=args.seed,
    )
    save_model(args.out, bundle.prior, bundle.skeleton, bundle.layout, bundle.training_poses, bundle.meta)
    prior = bundle.prior
    return f"trained {prior.kind} (q={prior.latent_dim}) on {len(bundle.training_poses)} poses -> {args.out}"


def cmd_simulate(args: argparse.Namespace) -> str:
    from sgprob.observations import PAPER_KEYPOINTS, simulate, write_observations

    motion = _load_motion(args)
    start, stop = _frame_range(args.frames, motion)
    if args.scale != 1.0:
        motion = motion.with_skeleton(motion.skeleton.scaled(args.scale))
    preset = PAPER_KEYPOINTS.get(args.keypoints.strip())
    keypoints = list(preset) if preset else [name.strip() for name in args.keypoints.split(",") if name.strip()]
    step = args.step if args.step is not None else max(1, round(motion.fps / OBSERVATION_FPS))
    observations, truth = simulate(
        motion,
        keypoints,
        camera=args.camera,
        azimuth_deg=args.azimuth,
        noise=args.noise,
        dropout=args.dropout,
        start=start,
        stop=stop,
        step=step,
        rng=args.seed,
    )
    write_observations(observations, args.out)
    summary = f"simulated {len(observations.uv)} frames x {len(keypoints)} keypoints -> {args.out}"
    if args.truth is not None:
        truth.save(args.truth)
        summary += f", truth -> {args.truth}"
    return summary


def cmd_track(args: argparse.Namespace) -> str:
    from sgprob.models import load_model
    from sgprob.observations import read_observations
    from sgprob.tracking import backend_config, track

    fields = {}
    if args.move_steps:
        if args.backend != "pf":
            raise InputError("--move-steps applies to --backend pf only")
        fields["move_steps"] = args.move_steps
    if args.history is not None:
        choices = {"mcmc": ("gaussian", "map"), "map": ("map", "laplace")}.get(args.backend, ())
        if args.history not in choices:
            raise InputError(f"--history {args.history} does not apply to --backend {args.backend} "
                             "(mcmc: gaussian or map; map: map or laplace)")
        fields["history"] = args.history
    if args.lag:
        if args.backend != "mcmc":
            raise InputError("--lag applies to --backend mcmc only")
        fields["lag"] = args.lag
    config = backend_config(args.backend, args.config, **fields) if (fields or args.config) else None
    bundle = load_model(args.model)
    observations = read_observations(args.observations, skeleton=bundle.skeleton)
    result = track(
        bundle,
        observations,
        backend=args.backend,
        use_prior=not args.no_prior,
        particles=args.particles,
        rng=args.seed,
        progress=_progress(args),
        n_jobs=args.jobs,
        config=config,
    )
    result.save(args.out)
    per_frame = float(np.mean(result.runtime_s)) if len(result.runtime_s) else 0.0
    return (
        f"tracked {len(result.joints3d)} frames with {args.backend} "
        f"({result.prior} prior, {per_frame * 1e3:.1f} ms/frame) -> {args.out}; "
        + _image_fit_summary(result.extras["reprojection_rms_px"], float(result.extras["sigma_px"]))
        + (_mixing_summary(result.extras["rhat"], result.extras["ess_bulk"]) if "rhat" in result.extras else "")
        + (_particle_summary(result.extras["ess"]) if result.backend == "pf" else "")
    )


# A particle filter's weights below this many effective particles: its intervals come from a handful of
# particles (from one, zero wide) and say little about the posterior's width.
FEW_PARTICLES = 10


def _particle_summary(ess: np.ndarray) -> str:
    """The PF frames whose weights collapsed onto a few particles."""
    return (f"; particles: ESS < {FEW_PARTICLES} on {int(np.sum(ess < FEW_PARTICLES))} of {len(ess)} frames "
            f"(min {np.min(ess):.1f}; intervals there are narrow or zero wide)" if len(ess) else "")


def _mixing_summary(rhat: np.ndarray, ess_bulk: np.ndarray) -> str:
    """The MCMC frames whose walkers disagree (R̂ above UNMIXED_RHAT) or give fewer than 200 effective samples."""
    from sgprob.inference.convergence import UNMIXED_RHAT, unmixed

    return (f"; sampler: R̂ > {UNMIXED_RHAT} on {int(unmixed(rhat).sum())} of {len(rhat)} frames, bulk "
            f"ESS < 200 on {int(np.sum(ess_bulk < 200))} (min {np.nanmin(ess_bulk):.0f})" if len(rhat) else "")


def _image_fit_summary(rms_px: np.ndarray, sigma_px: float) -> str:
    from sgprob.results import expected_image_fit, image_misfit, misfit_threshold

    misfit = image_misfit(rms_px, sigma_px)
    text = (f"keypoints fitted to {np.nanmedian(rms_px):.1f} px RMS (median; {expected_image_fit(sigma_px):.1f} "
            "expected), "
            if np.any(np.isfinite(rms_px)) else "no keypoint visible, ")
    text += f"{int(misfit.sum())} of {len(rms_px)} frames above {misfit_threshold(sigma_px):.1f} px"
    if misfit.mean() > 0.25:
        text += " - the motion, skeleton or keypoints may not match the model (docs/uncertainty.md, 'Image fit')"
    return text


def cmd_evaluate(args: argparse.Namespace) -> None:
    from sgprob.results import evaluate, load_result

    try:
        metrics = evaluate(load_result(args.truth, truth=True), load_result(args.result))
    except InputError as error:
        raise InputError(f"{args.result} against the truth {args.truth}: {error}") from None
    text = json.dumps(metrics, indent=2)
    if args.out is not None:
        Path(args.out).write_text(text + "\n")
    print(text)
    summary = f"MPJPE {metrics['mpjpe_mm']:.1f} mm (root-relative {metrics['root_relative_mpjpe_mm']:.1f} mm)"
    if "coverage_90" in metrics:
        summary += f", 90% coverage {metrics['coverage_90']:.2f}"
    # Standard output is the JSON alone, for programs that read it; the summary line goes with the messages.
    print(summary, file=sys.stderr)


def cmd_plot_latent(args: argparse.Namespace) -> str:
    from sgprob.models import load_model
    from sgprob.plots import plot_latent

    bundle = load_model(args.model)
    plot_latent(bundle.prior, out=args.out)
    return f"latent plot of {bundle.prior.kind} -> {args.out}"


def cmd_render(args: argparse.Namespace) -> str:
    from sgprob.models import load_model
    from sgprob.observations import read_observations
    from sgprob.render import render_video
    from sgprob.results import load_result

    bundle = load_model(args.model)
    result = load_result(args.result)
    observations = read_observations(args.observations, skeleton=bundle.skeleton) if args.observations else None
    if observations is None and args.camera_from is None:
        raise InputError("render needs --observations (for the camera) or --camera-from OBS.json")
    camera_source = observations or read_observations(args.camera_from, skeleton=bundle.skeleton)
    render_video(
        bundle.skeleton,
        camera_source.camera,
        result,
        observations=observations,
        out=args.out,
        style=args.style,
    )
    return f"rendered {len(result.joints3d)} frames ({args.style}) -> {args.out}"


def cmd_diagnose(args: argparse.Namespace) -> str:
    from sgprob.diagnostics import diagnose

    summary = diagnose(args.result, args.out, truth=args.truth)
    text = f"diagnostics for {args.result} -> {args.out} ({len(summary.get('files', []))} files)"
    if "image_misfit" in summary:
        misfit = summary["image_misfit"]
        text += (f"; {len(misfit['frames'])} of {summary['frames']} frames fit the keypoints worse than "
                 f"{misfit['threshold_px']:.1f} px RMS")
    if "unmixed_frames" in summary:
        from sgprob.inference.convergence import UNMIXED_RHAT

        text += f"; R̂ > {UNMIXED_RHAT} on {len(summary['unmixed_frames'])} of {summary['frames']} frames"
    return text


def cmd_import(args: argparse.Namespace) -> str:
    from sgprob import importers
    from sgprob.observations import read_observations, write_observations

    template = read_observations(args.camera_from)
    observations = importers.import_keypoints(
        args.input,
        kind=args.format,
        skeleton=args.skeleton,
        camera=template.camera,
        fps=args.fps or template.fps,
        image_size=template.image_size,
        init=template.init,
    )
    write_observations(observations, args.out)
    return f"imported {len(observations.uv)} frames of {args.format} keypoints -> {args.out}"


def cmd_demo(args: argparse.Namespace) -> str:
    from sgprob.demo import run_demo

    report = run_demo(out=args.out, quick=args.quick, progress=_progress(args), rng=args.seed)
    return f"demo report ({report.source}) -> {report.index}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sgprob", description=__doc__.splitlines()[0])
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    def verb(name: str, handler, help_text: str) -> argparse.ArgumentParser:
        sub = verbs.add_parser(name, help=help_text, description=help_text)
        sub.set_defaults(handler=handler)
        sub.add_argument("--quiet", action="store_true", help="no progress bars")
        return sub

    train = verb("train", cmd_train, "learn a pose prior from one motion-capture exemplar")
    _add_motion_arguments(train)
    train.add_argument("--poses", type=int, default=None, help="subsample evenly to N poses")
    train.add_argument("--kind", choices=["sgplvm", "pca"], default="sgplvm")
    train.add_argument("--latent-dim", type=int, default=2)
    train.add_argument("--active-set", type=int, default=None,
                       help="number of active points M of an SGPLVM (default: every training pose, up to 140)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--out", type=Path, required=True)

    sim = verb("simulate", cmd_simulate, "make an observation file (and ground truth) from motion capture")
    _add_motion_arguments(sim)
    sim.add_argument("--step", type=int, default=None, help="keep every K-th frame (default: down to 30 fps)")
    sim.add_argument("--keypoints", required=True,
                     help="comma-separated joint names, or the paper's set: 'golf' (CMU BVH: knees, ankles, head, "
                          "hands) or 'walk' (CMU ASF: ankles, knees, chest, head, left shoulder, elbow and hand)")
    sim.add_argument("--noise", type=float, default=3.0, help="Gaussian pixel noise sigma")
    sim.add_argument("--dropout", type=float, default=0.0, help="probability that a keypoint is missing")
    sim.add_argument("--camera", choices=["face", "side"], default="face")
    sim.add_argument("--azimuth", type=float, default=0.0, help="extra camera azimuth about the vertical (deg)")
    sim.add_argument("--scale", type=float, default=1.0, help="scale every bone length (a different subject)")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--out", type=Path, required=True)
    sim.add_argument("--truth", type=Path, default=None)

    trk = verb("track", cmd_track, "track every frame of an observation file")
    trk.add_argument("--model", type=Path, required=True)
    trk.add_argument("--observations", type=Path, required=True)
    trk.add_argument("--backend", choices=["map", "mcmc", "pf"], default="map")
    trk.add_argument("--no-prior", action="store_true", help="dynamics only, no pose prior")
    trk.add_argument("--particles", type=int, default=1000, help="particle-filter size")
    trk.add_argument("--move-steps", type=int, default=0,
                     help="pf: random-walk Metropolis steps per particle and frame (resample-move; 0: off)")
    trk.add_argument("--history", choices=["gaussian", "map", "laplace"], default=None,
                     help="what each frame's dynamics are conditioned on. mcmc: a Gaussian propagated from the "
                          "previous frames' draws (default) or their MAP estimates (map, eq. 9); map backend: "
                          "the previous estimates (map, default) or a Gaussian from their Laplace approximations")
    trk.add_argument("--lag", type=int, default=0,
                     help="mcmc with the Gaussian history: smooth each frame over the next LAG frames (0: filter)")
    trk.add_argument("--config", default=None, metavar="JSON",
                     help="overrides of the backend's configuration (MapConfig, McmcConfig or PFConfig) as a JSON "
                          "object, e.g. '{\"damping_G\": [0.5, 1.0]}'; --history, --lag and --move-steps win")
    trk.add_argument("--jobs", type=int, default=1,
                     help="worker processes (mcmc with --history map, whose frames are independent)")
    trk.add_argument("--seed", type=int, default=0)
    trk.add_argument("--out", type=Path, required=True)

    ev = verb("evaluate", cmd_evaluate, "score a tracking result against ground truth (JSON)")
    ev.add_argument("--truth", type=Path, required=True)
    ev.add_argument("--result", type=Path, required=True)
    ev.add_argument("--out", type=Path, default=None, help="also write the JSON here")

    pl = verb("plot-latent", cmd_plot_latent, "plot a prior's latent space (paper Fig. 2)")
    pl.add_argument("--model", type=Path, required=True)
    pl.add_argument("--out", type=Path, required=True)

    rn = verb("render", cmd_render, "render a tracking result as MP4 or a PNG strip")
    rn.add_argument("--model", type=Path, required=True)
    rn.add_argument("--result", type=Path, required=True)
    rn.add_argument("--observations", type=Path, default=None)
    rn.add_argument("--camera-from", type=Path, default=None, help="observation file to take the camera from")
    rn.add_argument("--style", choices=["skeleton", "volumetric"], default="volumetric")
    rn.add_argument("--out", type=Path, required=True)

    dg = verb("diagnose", cmd_diagnose, "posterior diagnostics of a sampled tracking result")
    dg.add_argument("--result", type=Path, required=True)
    dg.add_argument("--truth", type=Path, default=None)
    dg.add_argument("--out", type=Path, required=True)

    im = verb("import", cmd_import, "convert COCO-17 or OpenPose BODY_25 keypoints into an observation file")
    im.add_argument("--format", choices=["coco", "openpose"], required=True)
    im.add_argument("--input", type=Path, required=True, help="COCO results JSON or OpenPose JSON folder")
    im.add_argument("--skeleton", choices=["asf", "bvh"], default="asf", help="joint naming to map onto")
    im.add_argument("--camera-from", type=Path, required=True,
                    help="observation file giving the camera, image size and the initial root pose")
    im.add_argument("--fps", type=float, default=None)
    im.add_argument("--out", type=Path, required=True)

    dm = verb("demo", cmd_demo, "train, track with the three backends and write a report")
    dm.add_argument("--out", type=Path, default=Path("sgprob-demo"))
    dm.add_argument("--quick", action="store_true", help="reduced settings (used by the tests)")
    dm.add_argument("--seed", type=int, default=0)
    return parser


def _print_error(message: str) -> None:
    """One line on stderr, whatever the message holds."""
    print("sgprob: error: " + " ".join(message.split()), file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        summary = args.handler(args)
        if summary is not None:
            print(summary)
    except SgprobError as error:
        _print_error(str(error))
        return EXIT_INPUT_ERROR
    except OSError as error:
        where = f"{error.filename}: " if error.filename else ""
        _print_error(f"{where}{error.strerror or error}")
        return EXIT_INPUT_ERROR
    return 0


if __name__ == "__main__":
    sys.exit(main())
