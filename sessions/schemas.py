"""Topic names, image encodings and message schemas of a benchctl session (the one place).

Images are ``foxglove.RawImage`` protobuf messages so Foxglove shows them; numeric topics
are JSON messages with a ``jsonschema`` schema so Foxglove can plot their fields.
Phases are in rad at the WFS wavelength, times in s (loop clock) or ns (host log time).
"""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap_protobuf.schema import build_file_descriptor_set

WFS_IMAGE = "/wfs/image"
SCIENCE_IMAGE = "/science/image"
SLM_PHASE = "/slm/phase"  # decimated mono8 levels of the SLM pupil region
LOOP_ESTIMATE = "/loop/estimate"
LOOP_COMMAND = "/loop/command"
LOOP_TELEMETRY = "/loop/telemetry"
# Simulation only: 32FC1 phase on the model pupil grid, rad at the WFS wavelength, NaN
# outside the pupil.
TRUTH_TURBULENCE = "/sim/truth/turbulence"
TRUTH_RESIDUAL = "/sim/truth/residual"
# Light carried by each model pixel (illuminated fraction × coherence), the weights of the residual rms.
TRUTH_WEIGHT = "/sim/truth/weight"

SESSION_METADATA = "benchctl.session"
# How the run ended, written once when the loop has stopped (absent from a file cut short):
# state (completed | diverged | interrupted | fault), reason, signal, frames_run, closed_at
# (the frame the loop really closed at, or null), ended_utc, dropped_frames, fault_counts
# (kind -> count) and faults (up to MAX_FAULTS_RECORDED of {frame, device, kind, detail}).
END_STATE = "benchctl.end"
MAX_FAULTS_RECORDED = 1000
PSF_REFERENCE = "psf_reference.npy"  # diffraction-limited science PSF, same grid as /science/image

IMAGE_TOPICS = frozenset({WFS_IMAGE, SCIENCE_IMAGE, SLM_PHASE, TRUTH_TURBULENCE, TRUTH_RESIDUAL, TRUTH_WEIGHT})
DEFAULT_DROPPABLE = frozenset({SLM_PHASE})

IMAGE_SCHEMA_NAME = RawImage.DESCRIPTOR.full_name  # "foxglove.RawImage"
IMAGE_MESSAGE_ENCODING = "protobuf"
JSON_MESSAGE_ENCODING = "json"
JSON_SCHEMA_ENCODING = "jsonschema"

# RawImage encoding -> little-endian pixel dtype (mono16 is little-endian uint16).
ENCODING_DTYPES: dict[str, np.dtype] = {
    "mono8": np.dtype("<u1"),
    "mono16": np.dtype("<u2"),
    "32FC1": np.dtype("<f4"),
}

_NUMBER_OR_NULL = {"type": ["number", "null"]}

TELEMETRY_SCHEMA = {
    "title": "benchctl.loop.Telemetry",
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "description": "loop frame number"},
        "t_s": {"type": "number", "description": "loop clock, s"},
        "loop_closed": {"type": "boolean"},
        "state": {"type": "string", "description": "loop state machine state"},
        "strehl": {**_NUMBER_OR_NULL, "description": "science Strehl ratio"},
        "residual_rms_nm": {**_NUMBER_OR_NULL, "description": "residual wavefront rms over the full pupil, nm"},
        "residual_inner_rms_nm": {**_NUMBER_OR_NULL, "description": "residual rms over the inner pupil r < 0.9 R, nm"},
        "fitting_residual_nm": {
            **_NUMBER_OR_NULL,
            "description": "209-mode fitting residual of the turbulence, nm (every 10th closed frame, else null)",
        },
        "timings_ms": {
            "type": "object",
            "additionalProperties": {"type": "number"},
            "description": "time spent in each loop stage, ms",
        },
        "latency_ms": {"type": "number", "description": "WFS exposure end to SLM write, ms"},
        "dropped_frames": {"type": "integer", "description": "camera frames dropped so far"},
        "command_norm_rad": {"type": "number", "description": "norm of the modal command, rad"},
    },
    "required": ["frame", "t_s", "loop_closed", "state", "latency_ms", "dropped_frames"],
}

MODES_SCHEMA = {
    "title": "benchctl.loop.Modes",
    "type": "object",
    "properties": {
        "frame": {"type": "integer", "description": "loop frame number"},
        "modes_rad": {
            "type": "array",
            "items": {"type": "number"},
            "description": "Noll modes j = 2..., rad rms at the WFS wavelength",
        },
    },
    "required": ["frame", "modes_rad"],
}

JSON_SCHEMAS: dict[str, dict] = {
    LOOP_ESTIMATE: MODES_SCHEMA,
    LOOP_COMMAND: MODES_SCHEMA,
    LOOP_TELEMETRY: TELEMETRY_SCHEMA,
}


class ChannelSchema(NamedTuple):
    """What a topic's MCAP channel and schema records hold."""

    name: str  # schema name, e.g. "foxglove.RawImage"
    encoding: str  # schema encoding: "protobuf" or "jsonschema"
    data: bytes  # FileDescriptorSet or jsonschema
    message_encoding: str  # "protobuf" or "json"


def channel_schema(topic: str) -> ChannelSchema:
    """The schema of a known topic (``IMAGE_TOPICS`` or ``JSON_SCHEMAS``)."""
    if topic in IMAGE_TOPICS:
        # The FileDescriptorSet of RawImage and its dependencies, as mcap_protobuf registers it.
        data = build_file_descriptor_set(RawImage).SerializeToString()
        return ChannelSchema(IMAGE_SCHEMA_NAME, "protobuf", data, IMAGE_MESSAGE_ENCODING)
    schema = JSON_SCHEMAS[topic]
    return ChannelSchema(schema["title"], JSON_SCHEMA_ENCODING, json.dumps(schema).encode(), JSON_MESSAGE_ENCODING)
