"""A third-party camera driver as benchctl sees one: kind, summary, a strict Settings model.

Only what the registry and ``benchctl drivers list`` / ``config validate`` touch is here;
it never opens anything.
"""

from pydantic import BaseModel, ConfigDict, Field


class AcmeSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    serial: str = Field("ACME-0", description="camera serial number")
    exposure_s: float = Field(1e-3, gt=0, le=1, description="exposure, s (0 < t <= 1 s)")


class AcmeCamera:
    kind = "camera"
    summary = "ACME test camera (third-party plugin fixture)"
    Settings = AcmeSettings

    def __init__(self, settings: AcmeSettings, context):
        self.settings, self.context = settings, context
