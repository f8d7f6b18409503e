"""The key fields every node shares: ``--insecure``, and the check that a node has keys.

Keys are on by default: a node (cloud, link, vehicle) started without keys refuses to start, in
one line naming ``bevsplit keys generate`` and ``--insecure`` (:data:`common.wire.auth.NO_KEYS`),
unless ``--insecure`` is given; a node run ``--insecure`` says so at start and repeats the warning
in its summary (:data:`INSECURE_WARNING`, under ``"warnings"``).
"""

from __future__ import annotations

from pydantic import BaseModel, Field

from common.cli.meta import cli
from common.wire.auth import NO_KEYS

#: Help panel of the key fields.
KEYS = "Keys"
#: Said at start and repeated in the summary of a node run with ``--insecure``.
INSECURE_WARNING = (
    "WARNING: --insecure: datagrams are not authenticated, so any host that can reach this node "
    "can impersonate any vehicle (send frames as it, steal or forge its replies, evict it)"
)


class KeyFields(BaseModel):
    insecure: bool = Field(
        False,
        description="Run without keys (datagrams not authenticated: any host can impersonate any "
        "vehicle). Without it a node refuses to start without keys; the warning is repeated in "
        "the run's summary.",
        json_schema_extra=cli(KEYS),
    )

    def check_keys(self, has_keys: bool) -> None:
        """Keys, or ``--insecure`` (``ValueError``, one line, if neither). With keys,
        ``--insecure`` changes nothing: the keys are used."""
        if not has_keys and not self.insecure:
            raise ValueError(NO_KEYS)

    def warnings(self) -> list[str]:
        """What the run's summary repeats under ``"warnings"``: the node runs without keys."""
        return [INSECURE_WARNING] if self.insecure and not self.has_keys else []

    @property
    def has_keys(self) -> bool:
        return any(
            getattr(self, name, None) is not None
            for name in ("hmac_keys", "hmac_key", "hmac_key_file")
        )
