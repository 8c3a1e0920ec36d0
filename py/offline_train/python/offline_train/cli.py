"""``python -m offline_train`` / ``offline-train``: one subcommand per stage, ``pipeline``, ``push``,
``serve`` (the online-learning service), ``scenario-figure``, ``false-alarm-figure``,
``detector-compare`` (river's drift detectors on the sequential test's residual streams) and
``import-rig`` (a real rig record as a table for the data source), ``calibrate`` (the physics model
fitted to records: a physics file)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import config as configmod
from .pipeline import STAGES, run_pipeline, run_stage


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="offline-train", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pipeline", help="run every stage in order")
    p.add_argument("--config", required=True, help="TOML file, or 'quick' / 'paper' for the packaged ones")
    p.add_argument("--run", type=Path, default=None, help="run folder (default runs/<config name>)")
    p.add_argument("--from-stage", choices=STAGES, default=None, help="skip the stages before this one")
    for s in STAGES:
        q = sub.add_parser(s, help=f"run the {s} stage")
        q.add_argument("--config", default="quick")
        q.add_argument("--run", type=Path, default=None)
    q = sub.add_parser("push", help="push a posterior file to a running twin")
    q.add_argument("file", type=Path)
    q.add_argument("--connect", default="tcp/127.0.0.1:7447")
    q.add_argument("--site", default="lab")
    q.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        help="PEM ed25519 key to sign with (default state/keys/trainer.key.pem)",
    )
    q.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="zenoh JSON5 config (the trainer role of the authenticated bus; docs/SECURITY.md) instead of --connect",
    )
    q = sub.add_parser("sign", help="write FILE.sig, the signature the twin checks, beside a posterior file")
    q.add_argument("file", type=Path)
    q.add_argument(
        "--signing-key", type=Path, default=None, help="PEM ed25519 key (default state/keys/trainer.key.pem)"
    )
    q = sub.add_parser("serve", help="online learning: answer the twin's retrain requests with new posteriors")
    q.add_argument("--connect", default="tcp/127.0.0.1:7447", help="zenoh endpoint (peer, no listen, no scouting)")
    q.add_argument("--site", default="lab")
    q.add_argument("--model", type=Path, default=Path("models/default.safetensors"), help="posterior to start from")
    q.add_argument("--config", default="online", help="TOML file, or 'online' / 'quick' for the packaged ones")
    q.add_argument("--once", action="store_true", help="exit after the first request (exit code 1 if it failed)")
    q.add_argument("--workdir", type=Path, default=None, help="also write each new posterior and its provenance here")
    q.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        help="PEM ed25519 key the pushes are signed with (default state/keys/trainer.key.pem)",
    )
    q.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        help="zenoh JSON5 config (TLS, roles; docs/SECURITY.md) instead of --connect",
    )
    q.add_argument(
        "--trusted-key",
        type=Path,
        action="append",
        default=[],
        help="PEM public key whose posteriors the trainer may build on, besides its own; repeat for several",
    )
    q.add_argument(
        "--unsigned-model",
        action="store_true",
        help="start from a --model without a .sig from a trusted key (otherwise an error)",
    )
    q.add_argument(
        "--stage-delay-s",
        type=float,
        default=None,
        help="test aid: work this many seconds more at every stage, as on a loaded host ([service] stage_delay_s)",
    )
    q = sub.add_parser("replay", help="train one recorded retrain request of a scenario run again (another seed)")
    q.add_argument("--run", type=Path, required=True, help="the scenario run's folder (run.mcap, trainer/, keys/)")
    q.add_argument("--request", required=True, help="the request id, or the node's number after its last '/'")
    q.add_argument("--seed", type=int, default=None, help="the trainer's seed instead of the config's")
    q.add_argument("--config", default="online", help="TOML file, or 'online' / 'quick' for the packaged ones")
    q.add_argument("--out", type=Path, required=True, help="where to write the posterior (safetensors)")
    q = sub.add_parser("scenario-figure", help="the paper's scenario figure from a scenario run folder")
    q.add_argument("--run", type=Path, required=True, help="folder with trace.csv, events.json, scorecard.json")
    q.add_argument("--out", type=Path, default=None, help="output PNG (default RUN/scenario.png)")
    q = sub.add_parser("false-alarm-figure", help="the trade-off figure of `sensitivity batch` from its folder")
    q.add_argument("--run", type=Path, required=True, help="folder with false_alarm.json")
    q.add_argument("--out", type=Path, default=None, help="output PNG (default RUN/false_alarm.png)")
    q = sub.add_parser(
        "detector-compare",
        help="river's ADWIN and Page-Hinkley on `sensitivity batch --streams`'s residual streams, beside the CUSUM",
    )
    q.add_argument("--run", type=Path, required=True, help="folder with streams/ and false_alarm.json")
    q.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    q = sub.add_parser("import-rig", help="convert a rig record (.mat) to a table and its tag map")
    q.add_argument("file", type=Path, help="one of the rig's .mat records")
    q.add_argument("--out", type=Path, required=True, help="FILE.parquet or FILE.csv (tag map FILE.tags.toml beside)")
    q = sub.add_parser("calibrate", help="fit the physics model to measured records; write a physics file")
    q.add_argument("tables", type=Path, nargs="+", help="records to fit on (tables, tag map FILE.tags.toml beside)")
    q.add_argument("--hold-out", type=Path, action="append", default=[], help="a record scored, never fitted (repeat)")
    q.add_argument("--out", type=Path, required=True, help="the physics file to write (TOML)")
    q.add_argument("--window-s", default="0:240", help="calibration window START:END [s] from each record's start")
    q.add_argument("--report", type=Path, default=None, help="folder for calibration.json and calibration.png")
    q = sub.add_parser("adapt", help="transfer learning: retrain a posterior on records' first minutes")
    q.add_argument("tables", type=Path, nargs="+", help="records whose windows to train on (tag maps beside)")
    q.add_argument("--model", type=Path, default=Path("models/default.safetensors"), help="the posterior to adapt")
    q.add_argument("--out", type=Path, required=True, help="the adapted posterior (.safetensors)")
    q.add_argument("--window-s", default="0:240", help="window START:END [s] of each record")
    q.add_argument("--config", default="online", help="the online service's config (file or packaged name)")
    q.add_argument("--hold-out", type=Path, action="append", default=[], help="a record scored, never trained on")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "adapt":
            import json

            from .adapt import adapt
            from .calibrate import window_arg

            print(
                json.dumps(
                    adapt(
                        args.model,
                        args.tables,
                        args.out,
                        window_arg(args.window_s),
                        args.config,
                        hold_out=args.hold_out,
                    ),
                    indent=1,
                )
            )
            return 0
        if args.cmd == "calibrate":
            from .calibrate import print_report, run, window_arg

            report = run(args.tables, args.hold_out, args.out, window_arg(args.window_s), args.report)
            print_report(report)
            return 0
        if args.cmd == "serve":
            from .serve import serve

            return serve(
                args.connect,
                args.site,
                args.model,
                args.config,
                args.once,
                args.workdir,
                signing_key=args.signing_key,
                zenoh_config=args.zenoh_config,
                stage_delay_s=args.stage_delay_s,
                trusted_keys=args.trusted_key,
                unsigned_model=args.unsigned_model,
            )
        if args.cmd == "replay":
            from .replay import replay

            print(f"wrote {replay(args.run, args.request, args.seed, args.config, args.out)}")
            return 0
        if args.cmd == "scenario-figure":
            from .scenario_figure import scenario_figure

            print(f"wrote {scenario_figure(args.run, args.out)}")
            return 0
        if args.cmd == "false-alarm-figure":
            from .false_alarm_figure import false_alarm_figure

            print(f"wrote {false_alarm_figure(args.run, args.out)}")
            return 0
        if args.cmd == "detector-compare":
            from .detector_compare import main as detector_compare

            return detector_compare(args.run, args.workers)
        if args.cmd == "import-rig":
            from .rig import import_rig

            table, tags = import_rig(args.file, args.out)
            print(f"wrote {table} and {tags}")
            return 0
        if args.cmd == "push":
            from .bus import push_posterior
            from .signing import DEFAULT_SIGNING_KEY

            key = args.signing_key or DEFAULT_SIGNING_KEY
            if args.zenoh_config is not None:
                import time

                import zenoh

                with zenoh.open(zenoh.Config.from_file(str(args.zenoh_config))) as session:
                    time.sleep(0.5)  # let the router tell this client where the twin is
                    v = push_posterior(
                        args.file, connect=str(args.zenoh_config), site=args.site, signing_key=key, session=session
                    )
            else:
                v = push_posterior(args.file, connect=args.connect, site=args.site, signing_key=key)
            print(f"accepted version {v}")
            return 0
        if args.cmd == "sign":
            from . import signing

            key = signing.load_key(args.signing_key or signing.DEFAULT_SIGNING_KEY)
            print(f"wrote {signing.sign_file(args.file, key)}")
            return 0
        cfg = configmod.load(args.config)
        run = args.run or Path("runs") / cfg.name
        if args.cmd == "pipeline":
            stages = STAGES[STAGES.index(args.from_stage) :] if args.from_stage else STAGES
            times = run_pipeline(cfg, run, stages)
            print(f"pipeline '{cfg.name}' done in {times['total']:.1f} s; outputs in {run}")
        else:
            out = run_stage(args.cmd, cfg, run)
            print(f"stage {args.cmd} done in {out['wall_s']:.1f} s; outputs in {run}")
        return 0
    except (ValueError, KeyError, FileNotFoundError, RuntimeError, TimeoutError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
