"""``localisation import DATASET FILE OUTDIR``: convert a public dataset into a bag of the localisation schema.

Datasets: ``utias-2d`` (UTIAS Lost in the Woods, ``dataset2.mat``) and ``utias-stereo`` (UTIAS stereo
``dataset3.mat``). OUTDIR receives the MCAP bag, ``map.yaml``, ``params.yaml`` (for replay) and
``params_calibrated.yaml`` (the filter with calibration states: self-calibration for utias-2d, the Gauss-Markov
camera-pose state for utias-stereo). utias-stereo writes triangulated points, or with
``--stereo pixels`` the stereo pixels for the native stereo model. See ``docs/datasets.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from . import COMMANDS, CommandError, output_plan

DATASETS = ("utias-2d", "utias-stereo")


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "import",
        help=COMMANDS["import"][1],
        description="Convert a public robot dataset into an MCAP bag of the localisation schema "
        "(docs/bag_schema.md, docs/datasets.md), with a landmark map and a replay parameter file.",
    )
    p.add_argument("dataset", choices=DATASETS, help="which dataset FILE is")
    p.add_argument("file", type=Path, help="the dataset file (dataset2.mat / dataset3.mat)")
    p.add_argument("outdir", type=Path, help="output directory (created if needed)")
    p.add_argument("--max-range", type=float, metavar="R", help="utias-2d: keep only readings with range < R [m]")
    p.add_argument("--cartesian", action="store_true",
                   help="utias-2d: write the landmarks as Cartesian points with first-order covariance instead of "
                   "the native polar field set")
    p.add_argument("--stereo", choices=("pixels", "points"), default=None,
                   help="utias-stereo: write triangulated points with first-order covariance (points, the default) "
                   "or the stereo pixels for the native stereo model (pixels); docs/datasets.md compares them")
    p.add_argument("--force", action="store_true",
                   help="replace the files of an earlier import in OUTDIR (bag, map.yaml, params*.yaml)")
    return p


def run(args: argparse.Namespace) -> int:
    if not args.file.is_file():
        raise CommandError(f"dataset file not found: {args.file}")
    if args.dataset == "utias-2d":
        from lie_estimation.datasets import utias2d as module  # deferred: scipy, yaml, rosbags (the importer)

        if args.stereo is not None:
            raise CommandError("--stereo applies to utias-stereo only", 2)
        if args.max_range is not None and not args.max_range > 0:
            raise CommandError("--max-range must be > 0", 2)
        options = dict(max_range=args.max_range, cartesian=args.cartesian)
    else:
        from lie_estimation.datasets import utias_stereo as module  # deferred: scipy, yaml, rosbags (as above)

        if args.max_range is not None or args.cartesian:
            raise CommandError("--max-range and --cartesian apply to utias-2d only", 2)
        options = dict(stereo_output=args.stereo or "points")
    names = [(module.BAG_NAME, True), ("map.yaml", False), ("params.yaml", False), (module.CALIBRATED_PARAMS, False)]
    if args.outdir.exists() and not args.outdir.is_dir():
        raise CommandError(f"OUTDIR {args.outdir} is not a directory")
    plan = output_plan(args.force, [args.file], [(args.outdir / n, "", bag) for n, bag in names], create_dirs=True)
    plan.make_dirs()  # removed again if the import fails (cli.main)
    info = module.import_bag(args.file, args.outdir, overwrite=args.force, **options)
    print(f"wrote bag: {info['bag']} ({info['steps']} steps, {info['points']} landmark readings) "
          f"in {info['time']:.1f} s")
    print(f"wrote map: {info['map']}")
    print(f"wrote params: {info['params']}")
    if "params_calibrated" in info:
        print(f"wrote params: {info['params_calibrated']} (filter with calibration states, docs/datasets.md)")
    return 0
