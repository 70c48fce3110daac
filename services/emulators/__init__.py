"""Device emulators that speak the real byte protocols, for testing the bridge without a robot."""
