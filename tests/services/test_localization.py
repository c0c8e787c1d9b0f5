"""services.localization: the localizer configuration comes from the settings."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.config import Settings
from app.services.localization import localizer_config
from app.vision.localizer import PRESETS


def test_defaults_are_the_default_preset() -> None:
    assert localizer_config(Settings(admin_token="x")) == PRESETS["default"]


def test_verification_caps_and_counts_come_from_the_environment(monkeypatch) -> None:
    monkeypatch.setenv("WAYFINDER_VERIFY_QUERY_POINTS", "0")
    monkeypatch.setenv("WAYFINDER_VERIFY_REFERENCE_POINTS", "250")
    monkeypatch.setenv("WAYFINDER_VERIFY_TOP_N", "7")
    config = localizer_config(Settings(admin_token="x"))
    assert (config.verify.query_points, config.verify.reference_points, config.verify_top_n) == (0, 250, 7)
    assert config.verify.method == PRESETS["default"].verify.method


def test_a_negative_cap_is_refused_at_start() -> None:
    with pytest.raises(ValidationError, match="verify_query_points"):
        Settings(admin_token="x", verify_query_points=-1)
