"""``eve-serve-policy``: serve a checkpoint over openpi's websocket protocol (:mod:`eve_gym.policies.serve`)."""

from __future__ import annotations

import asyncio
import logging
import os
from dataclasses import dataclass

import torch
import tyro

from eve_gym.policies import serve, wire
from eve_gym.policies.factory import load_policy
from eve_gym.policies.openpi_adapter import openpi_stand_in

__all__ = ["ServeArgs", "main"]


@dataclass
class ServeArgs:
    """Command line of eve-serve-policy."""

    policy: str
    """A shipped checkpoint name (``PickCube-v1-diffusion``) or a checkpoint folder."""
    port: int = 8765
    """TCP port; 0 picks a free one (printed on start)."""
    host: str = "127.0.0.1"
    """Interface to bind; 127.0.0.1 serves this machine only. Any other needs a token (``--token``)."""
    token: str | None = None
    """Clients must send it as openpi's ``Authorization: Api-Key <token>`` header (RemoteChunkPolicy reads
    EVE_POLICY_TOKEN); default: the EVE_POLICY_TOKEN environment variable. Required off loopback."""
    max_frame_mb: float = 64.0
    """The largest request frame, MiB: a bigger one closes that client's connection (close code 1009)."""
    max_connections: int = 64
    """Clients served at once; more are answered HTTP 503."""
    seed: int = 0
    """Seed of the server's generator, used by requests that carry no random state."""
    torch_threads: int = 1
    """torch.set_num_threads: bitwise equality with an in-process run needs the same thread count."""
    methods: tuple[str, ...] = ()
    """Offer only these methods (``infer`` always; ``sample``, ``guided_sample``); empty: all the policy has.
    ``--methods infer`` serves as a plain openpi server would (the client samples K candidates by K calls)."""
    openpi_stand_in: bool = False
    """Serve a pixel flow policy as a stand-in for pi0: wrapped in openpi's ``infer(obs, noise=...)``
    interface and served through :class:`~eve_gym.policies.openpi_adapter.OpenPIAdapter` (batched K,
    guided sampling through its flow velocity), the path a real pi0 takes."""
    image_size: int | None = None
    """A pixel policy: ask clients for square images of this side (e.g. 224, openpi's size); the server
    resizes them back to the policy's own. Default: the policy's own size (records equal to in-process)."""


def main(argv: list[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)
    args = tyro.cli(ServeArgs, args=argv, description=serve.__doc__)
    if args.torch_threads < 1:
        raise SystemExit(f"eve-serve-policy: --torch-threads must be >= 1, got {args.torch_threads}")
    if args.policy.startswith(("ws://", "wss://")):
        raise SystemExit(f"eve-serve-policy: --policy must be a checkpoint, not a server url: {args.policy!r}")
    if args.image_size is not None and not 8 <= args.image_size <= 1024:
        raise SystemExit(f"eve-serve-policy: --image-size must be 8 to 1024, got {args.image_size}")
    token = args.token or os.environ.get(serve.TOKEN_ENV) or None
    if not serve.is_loopback(args.host) and not token:
        raise SystemExit(
            f"eve-serve-policy: --host {args.host} is not loopback: pass --token (or set "
            f"{serve.TOKEN_ENV}); clients send it as 'Authorization: Api-Key <token>'"
        )
    torch.set_num_threads(args.torch_threads)
    try:
        if args.openpi_stand_in:
            if args.image_size is not None:
                raise ValueError("--image-size is not available with --openpi-stand-in")
            policy = openpi_stand_in(args.policy)
        else:
            policy = load_policy(args.policy)
        server = serve.PolicyServer(
            policy,
            name=args.policy,
            host=args.host,
            port=args.port,
            seed=args.seed,
            methods=args.methods or None,
            image_size=args.image_size,
            token=token,
            max_frame_bytes=int(args.max_frame_mb * 2**20),
            max_connections=args.max_connections,
        )
    except (ValueError, TypeError) as e:
        raise SystemExit(f"eve-serve-policy: {e}") from None

    async def run() -> None:
        task = asyncio.create_task(server.serve())
        while not server._ready.is_set() and not task.done():
            await asyncio.sleep(0.01)
        if not task.done():
            cal = "with" if wire.META_CALIBRATION in server.metadata else "without"
            inputs = ", ".join(server.metadata.get(wire.META_INPUTS, {})) or "undeclared"
            print(
                f"eve-serve-policy: serving {args.policy} on {server.url} ({cal} calibration.json; inputs "
                f"{inputs}; methods {', '.join(server.metadata[wire.META_METHODS])})",
                flush=True,
            )
        await task

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    main()
