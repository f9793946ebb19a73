"""Shared fixtures: every physics test runs on each available device (CPU always, CUDA if present)."""
import pytest

from warpfdem.device import available_devices


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", available_devices())
