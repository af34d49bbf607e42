"""``localisation optimize GRAPH.g2o``: optimise a g2o pose graph and print the iteration report and final χ²."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..io.atomic import atomic_open
from . import CommandError, output_plan

SUMMARY = "optimise a g2o pose graph (SE2/SE3) by Gauss-Newton or Levenberg-Marquardt"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "optimize",
        help=SUMMARY,
        description="Read a g2o pose graph (VERTEX_SE2/EDGE_SE2 or VERTEX_SE3:QUAT/EDGE_SE3:QUAT), optimise it and "
        "print one line per iteration (cost, chi2, step norm, lambda) and the final chi2 = sum r^T Omega r with "
        "the tangent-space (Log) error. The first vertex is held fixed unless the file has FIX lines. A file of "
        "EDGE lines only (SE-Sync, Cartan-Sync benchmarks) needs --init odometry or lago. Exit status 1 when "
        "the solve fails (a singular system with --solver gn), 2 for a malformed graph.",
    )
    p.add_argument("graph", type=Path, metavar="GRAPH.g2o", help="g2o pose graph")
    p.add_argument("--output", type=Path, metavar="OUT.g2o", help="write the optimised graph")
    p.add_argument("--force", action="store_true", help="replace --output if it exists")
    p.add_argument("--solver", choices=("gn", "lm"), default="lm", help="Gauss-Newton or Levenberg-Marquardt (default)")
    p.add_argument("--init", choices=("file", "odometry", "lago"), default="file",
                   help="initial values: the file's vertices (default), composed odometry, or LAGO; the last two "
                   "need no VERTEX lines")
    p.add_argument("--max-iterations", type=int, default=100, metavar="N", help="at most N iterations (default 100)")
    p.add_argument("--quiet", action="store_true", help="print only the final line")
    return p


def run(args: argparse.Namespace) -> int:
    # deferred: scipy (the initialisation and the sparse solver), loaded once the arguments parse
    from lie_estimation.smoothing.g2o import G2oError, read_g2o, write_g2o  # deferred: scipy (its graph, as above)
    from lie_estimation.smoothing.init import initialize  # deferred: scipy (as above)
    from lie_estimation.smoothing.solver import SolverOptions, optimize  # deferred: scipy (as above)

    if not args.graph.is_file():
        raise CommandError(f"graph not found: {args.graph}")
    if args.max_iterations < 0:
        raise CommandError("--max-iterations must be >= 0", status=2)
    output_plan(args.force, [args.graph], [(args.output, "--output", False)])
    t0 = time.perf_counter()
    try:
        pg = read_g2o(args.graph)
    except G2oError as err:
        raise CommandError(str(err), status=2) from None
    if not pg.has_vertices and args.init == "file":
        raise CommandError(f"{args.graph} has no VERTEX lines, so --init file has no initial values: "
                           "use --init odometry or --init lago", status=2)
    poses = initialize(pg, args.init)
    graph = pg.graph(poses)
    made = "" if pg.has_vertices else " (the file has no VERTEX lines: made from the edges' ids)"
    print(f"{args.graph.name}: {pg.group.__name__}, {len(pg)} vertices{made}, {len(pg.edges)} edges; "
          f"init {args.init} ({time.perf_counter() - t0:.3f} s), solver {args.solver}")
    cb = None if args.quiet else (lambda rec: print(rec.line(), flush=True))
    if not args.quiet:
        c0 = graph.chi2()
        print(f"initial      cost {0.5 * c0:14.6e}  chi2 {c0:14.6e}")
    res = optimize(graph, SolverOptions(method=args.solver, max_iterations=args.max_iterations), callback=cb)
    print(f"{'converged' if res.converged else 'stopped'}: {res.reason}; {len(res.iterations)} iterations, "
          f"{res.time:.3f} s ({res.linear_solver})")
    print(f"final chi2 {res.chi2:.6e}")
    if res.failed:  # not a solution: nothing is written, and the status says so
        raise CommandError(f"{args.graph}: {res.reason} (iteration {len(res.iterations) + 1})")
    if args.output is not None:
        with atomic_open(args.output, "w", encoding="utf-8", overwrite=args.force) as f:
            write_g2o(f, pg, graph.values()[pg.group])
        print(f"wrote graph: {args.output}")
    return 0
