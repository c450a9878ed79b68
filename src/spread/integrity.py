"""A content digest inside the JSON files a run writes, so a changed file is named, not believed.

A results.json is the record of hours of compute; a flipped bit in a number or a name would
otherwise be printed by the report as if the run had measured it. The digest is the sha256 of
the file's content in a canonical form (sorted keys, no whitespace, the digest key left out), so
it survives reformatting and re-reading, and any change of a value, a key or the structure
breaks it. A file without the key (written before it existed) is read as it is.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

DIGEST_KEY = "content_sha256"


def content_digest(obj: dict[str, Any]) -> str:
    """sha256 of ``obj`` without its digest key, in canonical JSON."""
    content = {k: v for k, v in obj.items() if k != DIGEST_KEY}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def signed(obj: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``obj`` carrying the digest of its content."""
    return {**{k: v for k, v in obj.items() if k != DIGEST_KEY}, DIGEST_KEY: content_digest(obj)}


def digest_matches(obj: Any) -> bool | None:
    """True / False whether ``obj``'s digest matches its content; None for an object without one."""
    if not isinstance(obj, dict) or DIGEST_KEY not in obj:
        return None
    return obj[DIGEST_KEY] == content_digest(obj)


CHANGED = "its content does not match its digest: the file was changed after it was written"
