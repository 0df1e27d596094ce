"""The recording format's names and numbers, shared by the writer and the reader.

Everything a recording's bytes depend on that both sides must agree about lives here, once: the
version, the MCAP profile, topics, metadata record and attachment names, how chunks are cut and
compressed, and how ``sequence`` is derived. ``docs/recording-format.md`` describes the format in
prose; this module is its source of truth in code. Standard library only.
"""

from __future__ import annotations

from typing import TypeVar

#: Incremented on any change that is not additive (see "Versions" in docs/recording-format.md).
FORMAT_VERSION = 1
#: The MCAP header profile of every recording.
PROFILE = "rl-landscape"
#: Default Rerun application id of the ``.rrd`` beside the MCAP file.
APPLICATION_ID = "rl-landscape"
#: The eight bytes every MCAP file starts and ends with (``mcap.writer.MCAP0_MAGIC``).
MAGIC = b"\x89MCAP0\r\n"

# --- topics -----------------------------------------------------------------------------------

VECTOR_TOPIC_PREFIX = "/vectors/"
#: Topic of the events (e.g. ``diverged``).
EVENTS_TOPIC = "/events"


def step_topic(stream: str) -> str:
    """Topic of a step stream: ``/<stream>``."""
    return f"/{stream}"


def vector_topic(name: str) -> str:
    """Topic of a vector stream: ``/vectors/<name>``."""
    return VECTOR_TOPIC_PREFIX + name


# --- metadata records and attachments -----------------------------------------------------------

#: Name of the metadata record that describes the run (version, ids, config, streams...).
RUN_METADATA = "rl_landscape.run"
LAYOUT_METADATA_PREFIX = "rl_landscape.layout."
#: The run's config, also stored as an attachment.
CONFIG_ATTACHMENT = "config.json"
CONFIG_MEDIA_TYPE = "application/json"


def layout_metadata(vector: str) -> str:
    """Name of the metadata record that holds a vector stream's layout."""
    return LAYOUT_METADATA_PREFIX + vector


# --- chunks ---------------------------------------------------------------------------------------

#: Vector chunks are cut at about this many bytes of records, so reading one never inflates a
#: huge buffer.
VECTOR_CHUNK_BYTES = 4 * 2**20
#: Default number of records of one step stream per block, hence at most per step-stream chunk.
STEP_CHUNK_ROWS = 8192


def chunk_compressed(topic: str) -> bool:
    """Whether the chunks of ``topic`` are compressed (zstd: step streams and events). Vector chunks
    are not: trained float32 weights shrink by only ~7 % with zstd, and zstd would halve the write rate."""
    return not topic.startswith(VECTOR_TOPIC_PREFIX)


# --- message fields -----------------------------------------------------------------------------

#: MCAP's ``sequence`` is a uint32: the step modulo this.
SEQUENCE_MODULUS = 2**32

Steps = TypeVar("Steps")


def sequence(steps: Steps) -> Steps:
    """The MCAP ``sequence`` of a step (an int or an unsigned integer array): the step mod 2**32."""
    return steps & (SEQUENCE_MODULUS - 1)


__all__ = [
    "APPLICATION_ID",
    "CONFIG_ATTACHMENT",
    "CONFIG_MEDIA_TYPE",
    "EVENTS_TOPIC",
    "FORMAT_VERSION",
    "LAYOUT_METADATA_PREFIX",
    "MAGIC",
    "PROFILE",
    "RUN_METADATA",
    "SEQUENCE_MODULUS",
    "STEP_CHUNK_ROWS",
    "VECTOR_CHUNK_BYTES",
    "VECTOR_TOPIC_PREFIX",
    "chunk_compressed",
    "layout_metadata",
    "sequence",
    "step_topic",
    "vector_topic",
]
