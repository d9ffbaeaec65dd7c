"""``aqf serve`` and ``aqf client``."""

from __future__ import annotations

import contextlib
import os

import numpy as np

from aqf.cli_args import add_config_args, config_from_args, port_number, positive_float, positive_int
from aqf.errors import AQFError

COMPARED_FIELDS = ("episode_id", "step", "pose", "instruction", "ood", "chosen", "trajectory", "samples")


def cmd_serve(args) -> int:
    import asyncio
    import logging

    from aqf.eval.evaluate import load_for_eval
    from aqf.serve.protocol import ServeLimits
    from aqf.serve.server import PolicyServer, check_binding
    from aqf.serve.service import PolicyService

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    token = resolve_token(args.token, args.token_file)
    check_binding(args.host, token)  # before the model is loaded
    limits = ServeLimits(
        max_message_bytes=int(args.max_message_mb * 2**20),
        queue_size=args.queue_size,
        max_clients=args.max_clients,
        auth_timeout_s=args.auth_timeout_s,
        idle_timeout_s=args.idle_timeout_s,
        max_connections_per_ip=args.max_connections_per_ip,
    )
    lp, cfg = load_for_eval(args.checkpoint, None, list(args.overrides))
    server = PolicyServer(
        PolicyService(lp, cfg.eval.closed_loop, cfg.sim, str(args.checkpoint), compile=args.compile),
        args.host,
        args.port,
        token,
        limits,
        torch_threads=args.torch_threads,
        openpi_compat=not args.no_openpi_compat,
    )
    try:
        asyncio.run(server.serve_forever())
    except OSError as exc:
        raise AQFError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") from None
    return 0


def read_token_file(path: str) -> str:
    """The token in ``path`` (surrounding whitespace stripped); warns when others may read the file."""
    import stat
    import sys
    from pathlib import Path

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        mode = p.stat().st_mode
    except (OSError, UnicodeDecodeError) as exc:
        raise AQFError(f"--token-file '{path}' cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    token = text.strip()
    if not token or "\n" in token:
        raise AQFError(f"--token-file '{path}' must hold the token on one line")
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        print(f"warning: --token-file '{path}' is readable by other users (chmod 600 it)", file=sys.stderr)
    return token


def resolve_token(token: str | None, token_file: str | None) -> str | None:
    """``--token-file`` (preferred), else ``--token`` (visible in ``ps``: warned), else ``$AQF_SERVE_TOKEN``."""
    import sys

    from aqf.serve.server import TOKEN_ENV

    if token and token_file:
        raise AQFError("give either --token or --token-file, not both")
    if token_file:
        return read_token_file(token_file)
    if token:
        print(
            "warning: --token is visible to other users in `ps`; prefer --token-file or $AQF_SERVE_TOKEN",
            file=sys.stderr,
        )
        return token
    return os.environ.get(TOKEN_ENV) or None


def _run(agent, cfg, scenario: str, episodes: int, mode: str, seed: int):
    from aqf.eval.closed_loop import run_closed_loop
    from aqf.sim.scenarios import generate_episodes

    cc = cfg.eval.closed_loop
    eps, worlds, _ = generate_episodes(scenario, cc.domain, episodes, cc.episode_seed, cfg.sim)
    try:
        return run_closed_loop(agent, eps, worlds, cfg.sim, cfg.data, cc, mode, seed=seed)
    finally:
        for w in worlds.values():
            w.close()


def compare_loops(remote, local) -> dict:
    """Step-by-step comparison of two closed-loop results of the same episodes; at the first
    differing step, which fields differ and, for numeric ones, the largest absolute difference."""
    rs = [{k: s.get(k) for k in COMPARED_FIELDS} for s in remote.steps]
    ls = [{k: s.get(k) for k in COMPARED_FIELDS} for s in local.steps]
    first = next((i for i, (a, b) in enumerate(zip(rs, ls)) if a != b), None)
    same_eps = [(a["success"], a["control_steps"]) for a in remote.episodes] == [
        (b["success"], b["control_steps"]) for b in local.episodes
    ]
    fields: dict = {}
    if first is not None:
        for k in COMPARED_FIELDS:
            a, b = rs[first][k], ls[first][k]
            if a != b:
                fields[k] = _max_abs_difference(a, b)
    return {
        "steps_remote": len(rs),
        "steps_local": len(ls),
        "identical": rs == ls and same_eps,
        "first_difference": first,
        "differing_fields": fields,  # field -> max |remote - local| (None: not numeric or shapes differ)
    }


def _max_abs_difference(a, b) -> float | None:
    try:
        x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return float(np.abs(x - y).max()) if x.shape == y.shape and x.size else None


@contextlib.contextmanager
def _at_torch_threads(n: int | None):
    """Runs the block at ``n`` torch threads (None: as it is), restoring the count after."""
    import torch

    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(int(n))
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


def cmd_client(args) -> int:
    from aqf.eval.configuration_eval import INSTRUCTION_MODES
    from aqf.io import atomic_write_json
    from aqf.serve.client import PolicyClient, RemoteAgent
    from aqf.sim.scenarios import check_scenario

    if args.instructions not in INSTRUCTION_MODES:
        raise AQFError(f"--instructions must be one of {', '.join(INSTRUCTION_MODES)}")
    check_scenario(args.scenario)
    if args.out:
        from aqf.io import check_writable_file

        check_writable_file(args.out)  # before the remote run, not after it
    over = list(args.overrides) + [
        "eval.closed_loop.envs=1",
        f"eval.closed_loop.max_control_steps={args.max_control_steps}",
        f"eval.closed_loop.domain={args.domain}",
    ]
    lp = None
    if args.compare_local:
        from aqf.eval.evaluate import load_for_eval

        lp, cfg = load_for_eval(args.compare_local, None, over)
    else:
        args.overrides = over
        cfg = config_from_args(args)
    with PolicyClient(args.url, args.token, image_encoding=args.image_encoding) as client:
        meta = client.metadata
        print(
            f"connected to {args.url}: {meta.get('model')} (interface {meta.get('interface')}, routing "
            f"{meta.get('routing')}, step {meta.get('checkpoint_step')})"
        )
        cam = meta.get("camera", {})
        if (cam.get("width"), cam.get("height")) != (cfg.sim.camera.width, cfg.sim.camera.height):
            print(
                f"warning: the server's model was trained on {cam.get('width')}x{cam.get('height')} frames, "
                f"this simulator renders {cfg.sim.camera.width}x{cfg.sim.camera.height}"
            )
        remote = _run(RemoteAgent(client), cfg, args.scenario, args.episodes, args.instructions, cfg.seed)
    out = {
        "url": args.url,
        "model": meta.get("model"),
        "scenario": args.scenario,
        "mode": args.instructions,
        "episodes": [
            {k: e[k] for k in ("episode_id", "success", "spl", "control_steps", "collisions", "end_reason") if k in e}
            for e in remote.episodes
        ],
        "control_steps": len(remote.steps),
        "seconds": round(remote.seconds, 2),
    }
    for e in out["episodes"]:
        print(
            f"{e['episode_id']}: success={e.get('success')} steps={e.get('control_steps')} "
            f"collisions={e.get('collisions')}"
        )
    print(
        f"{len(remote.steps)} control steps through the server in {remote.seconds:.1f} s "
        f"({len(remote.steps) / max(remote.seconds, 1e-9):.1f} steps/s)"
    )
    rc = 0
    if lp is not None:
        from aqf.model.agent import PolicyAgent

        # the server's code path: compiled or eager as the server says
        agent = PolicyAgent.for_closed_loop(lp.model, cfg.eval.closed_loop, compile=bool(meta.get("compiled", False)))
        if meta.get("default_num_samples") not in (None, agent.num_samples):
            print(
                f"warning: the server samples {meta['default_num_samples']} trajectories per step, this "
                f"in-process loop {agent.num_samples}; pass the server's --preset / --set eval.closed_loop.* "
                "to compare like with like"
            )
        # at the server's worker's torch threads: a reduction split over another count of threads
        # may round differently, and a rounded-off bit can change a later step
        server_threads = meta.get("torch_threads")
        if server_threads is not None and (type(server_threads) is not int or server_threads < 1):
            print(
                f"warning: the server's metadata gives torch_threads={server_threads!r}, not a positive "
                "integer; the in-process loop runs at this process's own thread count"
            )
            server_threads = None
        with _at_torch_threads(server_threads) as threads:
            local = _run(agent, cfg, args.scenario, args.episodes, args.instructions, cfg.seed)
        out["compare_local"] = dict(compare_loops(remote, local), torch_threads=threads)
        c = out["compare_local"]
        diff = ", ".join(
            k + ("" if d is None else f" (max |difference| {d:.3g})") for k, d in c["differing_fields"].items()
        )
        print(
            f"remote vs in-process loop ({threads} torch threads): {c['steps_remote']} vs {c['steps_local']} steps; "
            + (
                "identical (instructions, poses, all samples, outcomes)"
                if c["identical"]
                else f"DIFFERENT from step {c['first_difference']}" + (f": {diff}" if diff else " (the outcomes)")
            )
        )
        rc = 0 if c["identical"] else 1
    if args.out:
        atomic_write_json(args.out, out)
        print(f"wrote {args.out}")
    return rc


def register(sub) -> None:
    s = sub.add_parser("serve", help="serve a trained policy over websockets + msgpack (loopback by default)")
    add_config_args(s)
    s.add_argument("--checkpoint", required=True, help="a policy folder (…/policy) written by `aqf train policy`")
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback; others need --token)")
    s.add_argument("--port", type=port_number, default=8000, help="TCP port (0: any free one)")
    s.add_argument(
        "--token-file",
        default=None,
        metavar="PATH",
        help="a file holding the shared token (preferred: unlike --token it is not visible in ps)",
    )
    s.add_argument(
        "--token",
        default=None,
        help="the shared token a client sends in its first message or as an "
        "'Authorization: Api-Key <token>' header (default $AQF_SERVE_TOKEN)",
    )
    s.add_argument(
        "--no-openpi-compat",
        action="store_true",
        help="refuse messages without 'type' instead of reading them as openpi observations",
    )
    s.add_argument("--queue-size", type=positive_int, default=8, help="inference requests that may wait (all clients)")
    s.add_argument("--max-clients", type=positive_int, default=16, help="authenticated connections at once")
    s.add_argument(
        "--max-connections-per-ip",
        type=positive_int,
        default=32,
        help="open connections from one address, authenticated or not",
    )
    s.add_argument(
        "--auth-timeout-s",
        type=positive_float,
        default=10.0,
        help="with a token: seconds a new connection has to send it before it is closed",
    )
    s.add_argument(
        "--idle-timeout-s",
        type=positive_float,
        default=600.0,
        help="an authenticated connection silent this long is closed",
    )
    s.add_argument("--max-message-mb", type=positive_float, default=8.0, help="largest accepted message")
    s.add_argument(
        "--torch-threads",
        type=positive_int,
        default=1,
        help="torch threads of the inference worker (default 1: on a 2-core CPU a worker thread at 2 "
        "OpenMP threads served ~3x slower)",
    )
    s.add_argument(
        "--compile",
        action="store_true",
        help="torch.compile the vision tower, language model, interface and denoiser (speed-up measured "
        "by aqf bench inference; the first requests compile for up to a minute or two)",
    )
    s.set_defaults(func=cmd_serve)

    c = sub.add_parser("client", help="drive closed-loop episodes in the simulator through a policy server")
    add_config_args(c)
    c.add_argument("--url", default="ws://127.0.0.1:8000")
    c.add_argument("--token", default=None, help="the server's shared token (default $AQF_SERVE_TOKEN)")
    c.add_argument("--scenario", default="door_obstacle")
    c.add_argument("--domain", default="shifted")
    c.add_argument("--episodes", type=positive_int, default=1)
    c.add_argument("--instructions", default="generated", help="generated or given")
    c.add_argument("--max-control-steps", type=positive_int, default=20)
    c.add_argument(
        "--image-encoding",
        choices=["raw", "png", "jpeg"],
        default="raw",
        help="how frames travel (raw and png are lossless)",
    )
    c.add_argument(
        "--compare-local",
        metavar="CKPT",
        default=None,
        help="also run the same episodes in-process with this checkpoint and check the results are identical",
    )
    c.add_argument("--out", default=None, help="write the episodes (and the comparison) as JSON")
    c.set_defaults(func=cmd_client)


__all__ = ["register", "compare_loops", "read_token_file", "resolve_token"]
