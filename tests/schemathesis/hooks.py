"""The contract's own check, loaded by schemathesis (SCHEMATHESIS_HOOKS): every 4xx answers with
the `Error` body of proto/openapi.yaml, a JSON object with a known `code` and a `message`."""
from __future__ import annotations

import json
import os
from pathlib import Path

import schemathesis
import yaml

SPEC = yaml.safe_load((Path(__file__).resolve().parents[2] / "proto" / "openapi.yaml").read_text())
CODES = set(SPEC["components"]["schemas"]["ErrorCode"]["enum"])
# One line per checked response, so the test can tell that the check ran.
LOG = os.environ.get("MT_ERROR_CHECK_LOG")


@schemathesis.check
def error_body_is_code_and_message(ctx, response, case):
    if not 400 <= response.status_code < 500:
        return None
    if LOG:
        with open(LOG, "a") as f:
            f.write(f"{response.status_code}\n")
    media = ",".join(response.headers.get("content-type", []))
    assert media.startswith("application/json"), f"a {response.status_code} with Content-Type {media!r}"
    try:
        body = json.loads(response.content)
    except ValueError as e:
        status, head = response.status_code, response.content[:200]
        raise AssertionError(f"a {status} whose body is not JSON ({e}): {head!r}") from e
    assert isinstance(body, dict), f"a {response.status_code} whose body is not an object: {body!r}"
    assert body.get("code") in CODES, f"`code` {body.get('code')!r} is not in the contract's ErrorCode"
    assert isinstance(body.get("message"), str) and body["message"], f"no `message`: {body!r}"
    assert isinstance(body.get("field", ""), str), f"`field` is not a string: {body!r}"
    assert set(body) <= {"code", "message", "field"}, f"keys outside {{code, message, field}}: {body!r}"
    return None
