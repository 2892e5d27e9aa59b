"""The data contract of an RP2 dataset as code (``SAMPLES.md``): the versioned sample schema."""

from schemas.sample_v1 import SAMPLE_SCHEMA, SCHEMA_VERSION, schema_as_json, validate_table

__all__ = ["SAMPLE_SCHEMA", "SCHEMA_VERSION", "schema_as_json", "validate_table"]
