"""The committed JSON Schemas of docs/schemas, for the tests that check outputs against them."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema

SCHEMAS = Path(__file__).parents[2] / "docs" / "schemas"
SKILL_POSE = json.loads((SCHEMAS / "skill_pose.schema.json").read_text())


def validate(obj: object, definition: str | None = None) -> None:
    """Validate ``obj`` against skill_pose.schema.json (a pose), or its ``$defs/<definition>``
    (``skill_output``, ``grasp``, ``contain``); jsonschema.ValidationError when it is not."""
    schema = SKILL_POSE if definition is None else {"$ref": f"#/$defs/{definition}", "$defs": SKILL_POSE["$defs"]}
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.Draft202012Validator(schema).validate(obj)
