"""``bevsplit keys``: the pre-shared keys of the vehicles.

``bevsplit keys generate --vehicles N --out keys.json`` writes one fresh 32-byte key per vehicle
(ids ``--first-id`` .. ``--first-id + N - 1``, from :mod:`secrets`) in the cloud's key file format,
``{"<vehicle id>": "<hex key>"}``, readable by its owner only (mode 0600). The cloud takes the file
with ``--hmac-keys``; a vehicle takes the same file with ``--hmac-keys`` (it uses its own entry) or
its key alone with ``--hmac-key``.
"""

from __future__ import annotations

import typer

from bevsplit.tool_settings import KeysGenerateSettings
from common.cli.errors import fail
from common.cli.files import check_output
from common.cli.options import node_command
from common.wire.auth import KeyFileError, generate_keys, load_key_file, write_key_file

app = typer.Typer(
    name="keys", help="Pre-shared keys of the vehicles.", no_args_is_help=True, add_completion=False
)


@app.callback()
def _root() -> None:
    """Pre-shared keys: every datagram between a vehicle and the cloud is authenticated with them."""


@app.command()
@node_command(KeysGenerateSettings, "keys generate")
def generate(settings: KeysGenerateSettings) -> None:
    """Write a fresh random key for each of N vehicles."""
    vehicles, out, first_id = settings.vehicles, settings.out, settings.first_id
    force, keep = settings.force, settings.keep
    if force and keep:
        fail("give --force or --keep, not both")
    last = first_id + vehicles - 1
    if last >= 1 << 32:
        fail(f"--first-id {first_id} --vehicles {vehicles}: ids must stay below 2**32")
    if keep and out.exists():
        try:
            held = load_key_file(out)
        except KeyFileError as exc:
            fail(f"--keep: {exc}")
        typer.echo(f"kept {out} ({len(held)} keys)")
        return
    check_output(out, "--out")
    keys = generate_keys(range(first_id, last + 1))
    try:
        write_key_file(out, keys, overwrite=force)
    except FileExistsError:
        fail(f"--out {out}: exists (--force overwrites it, --keep keeps it)")
    except OSError as exc:
        fail(f"--out {out}: cannot write: {exc.strerror or exc}")
    typer.echo(f"wrote {out}: keys of vehicles {first_id}..{last} (mode 0600)")
