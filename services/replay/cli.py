"""`decadqn replay`: run the replay service standalone until SIGTERM/SIGINT."""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
import secrets
import signal
import sys
import threading

from decadqn_files.atomic import write_atomic
from decadqn_files.private import secrets_dir
from services.replay.messages import DEFAULT_TABLE
from services.replay.server import ReplayServer, ServerConfig, TableConfig
from services.replay.spec import TableSpec, overcooked_paper_spec
from services.rpc import grpc_common


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="decadqn replay", description="Run the replay service (gRPC).")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; a non-loopback address needs a token)")
    p.add_argument("--port", type=int, default=0, help="port to bind; 0 picks a free one (printed)")
    p.add_argument("--token-file", help=f"file holding the bearer token (default: ${grpc_common.TOKEN_ENV}, if set; "
                                        "else a new token is generated and its file's path printed)")
    p.add_argument("--no-auth", action="store_true",
                   help="serve without a token (loopback only): any local user can then insert and sample")
    p.add_argument("--tls-cert", help="PEM certificate (chain) of the server; enables TLS with --tls-key")
    p.add_argument("--tls-key", help="PEM private key of the server")
    p.add_argument("--plaintext", action="store_true",
                   help="serve a non-loopback --host without TLS (a trusted network); refused otherwise")
    p.add_argument("--table", default=DEFAULT_TABLE, help=f"table name (default {DEFAULT_TABLE})")
    p.add_argument("--spec", help="JSON file: list of {name, dtype, shape, low?, high?}; 'overcooked-paper' "
                                  "for the OvercookedV2 paper preset; default: from the first insert")
    p.add_argument("--max-size", type=int, default=10_000, help="capacity in sequences (FIFO eviction)")
    p.add_argument("--min-size", type=int, default=1, help="sequences stored before sampling may start")
    p.add_argument("--samples-per-insert", type=float, default=None,
                   help="target samples per inserted sequence (default: no ratio, only --min-size)")
    p.add_argument("--error-buffer", type=float, default=None,
                   help="allowed drift of inserts*spi - samples (needed with --samples-per-insert)")
    p.add_argument("--seed", type=int, default=None, help="sampler seed")
    p.add_argument("--checkpoint-dir", help="directory for checkpoints; the latest is restored on start")
    p.add_argument("--checkpoint-interval", type=float, default=0.0, metavar="S",
                   help="checkpoint every S seconds when something changed (0: on request and at shutdown)")
    p.add_argument("--checkpoint-keep", type=int, default=2, help="checkpoints kept per table")
    p.add_argument("--metrics-port", type=int, default=0, help="Prometheus /metrics port (0: off)")
    p.add_argument("--metrics-host", default="127.0.0.1", help="address of the metrics endpoint")
    p.add_argument("--max-message-bytes", type=int, default=grpc_common.DEFAULT_MAX_MESSAGE_BYTES,
                   help="largest gRPC message accepted or sent")
    p.add_argument("--max-insert-sequences", type=int, default=4096, help="most sequences in one insert request")
    p.add_argument("--max-batch-size", type=int, default=4096, help="largest sample batch")
    p.add_argument("--workers", type=int, default=64, help="RPC threads (each open stream holds one)")
    p.add_argument("--log-level", default="INFO")
    return p


def _load_spec(arg: str | None) -> TableSpec | None:
    if arg is None:
        return None
    if arg == "overcooked-paper":
        return overcooked_paper_spec()
    return TableSpec.from_dicts(json.loads(Path(arg).read_text()))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        token = grpc_common.load_token(args.token_file)
        if args.no_auth and token:
            raise ValueError("--no-auth with a token (--token-file or $DECADQN_TOKEN): choose one")
        generated = token is None and not args.no_auth
        if generated:
            token = secrets.token_urlsafe(32)
        config = ServerConfig(
            host=args.host, port=args.port, token=token,
            tls_cert=args.tls_cert, tls_key=args.tls_key,
            tables=[TableConfig(name=args.table, max_size=args.max_size, min_size=args.min_size,
                                samples_per_insert=args.samples_per_insert, error_buffer=args.error_buffer,
                                spec=_load_spec(args.spec), seed=args.seed)],
            plaintext=args.plaintext,
            checkpoint_dir=args.checkpoint_dir, checkpoint_interval_s=args.checkpoint_interval,
            checkpoint_keep=args.checkpoint_keep, metrics_port=args.metrics_port, metrics_host=args.metrics_host,
            max_message_bytes=args.max_message_bytes, max_insert_sequences=args.max_insert_sequences,
            max_batch_size=args.max_batch_size, workers=args.workers,
        )
        server = ReplayServer(config)
        port = server.start()
        token_file = None
        if generated:
            token_file = write_atomic(secrets_dir() / f"replay-{port}.token", token + "\n", mode=0o600)
    except (ValueError, PermissionError, OSError, RuntimeError) as err:
        print(f"decadqn replay: {err}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def on_signal(signum, _frame):
        logging.getLogger(__name__).info("signal %d: shutting down", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # The first line is what scripts wait for: exactly "replay serving on HOST:PORT".
    print(f"replay serving on {grpc_common.host_port(args.host, port)}", flush=True)
    details = ["tls" if args.tls_cert else "plaintext", "token auth" if config.token else "no auth"]
    if server.metrics_port:
        details.append(f"metrics on {grpc_common.host_port(args.metrics_host, server.metrics_port)}")
    if token_file is not None:
        details.append(f"token in {token_file} (clients: --token-file or ${grpc_common.TOKEN_ENV})")
    print(f"replay: {', '.join(details)}", flush=True)
    while not stop.wait(0.2):  # a timed wait, so the signal handler gets to run promptly
        pass
    server.stop()
    if token_file is not None:
        token_file.unlink(missing_ok=True)
    print("replay stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
