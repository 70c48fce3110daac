"""Device drivers of the hardware bridge (serial IMU, CAN motors): thin shells over the byte
protocols in ``whleaper.devices.mip`` and ``whleaper.devices.mit_can``."""

from whleaper.errors import WhleaperError


class DeviceNotFoundError(WhleaperError):
    """A device's port or bus does not exist or cannot be opened."""
