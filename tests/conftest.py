"""Shared fixtures: every physics test runs on each available device (CPU always, CUDA if present).

WARPFDEM_TEST_DEVICES (comma list, e.g. "cuda:0") restricts the devices, e.g. to run the
suite on a GPU machine without repeating the CPU runs.
"""
import os

from warpfdem.device import available_devices


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        devices = available_devices()
        wanted = os.environ.get("WARPFDEM_TEST_DEVICES")
        if wanted:
            devices = [d for d in devices if d in wanted.split(",")]
        metafunc.parametrize("device", devices)
