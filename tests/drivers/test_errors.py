"""The driver error hierarchy and its context attributes."""

from __future__ import annotations

import pytest

from clutterscope.drivers import (
    DriverCommandError,
    DriverConnectError,
    DriverError,
    DriverTimeoutError,
    InterlockTripped,
)


@pytest.mark.parametrize(
    "error", [DriverConnectError, DriverCommandError, InterlockTripped, DriverTimeoutError]
)
def test_every_driver_error_is_a_driver_error_carrying_device_and_code(error):
    exc = error("it broke", device="mock-arm", code="broken")
    assert isinstance(exc, DriverError)
    assert (exc.device, exc.code) == ("mock-arm", "broken")
    assert str(exc) == "mock-arm: it broke [broken]"


def test_a_driver_timeout_is_also_a_builtin_timeout_error():
    assert issubclass(DriverTimeoutError, TimeoutError)
    with pytest.raises(TimeoutError):
        raise DriverTimeoutError("slow", device="mock-rail", code="timeout")
