"""services.localization: the localizer configuration comes from the settings."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from app.config import Settings
from app.services.localization import localizer_config, query_keypoint_cap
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


def test_a_photos_keypoint_cap_is_the_tighter_of_map_and_server() -> None:
    assert query_keypoint_cap(2000, 700) == 700
    assert query_keypoint_cap(500, 700) == 500
    assert query_keypoint_cap(2000, 0) == 2000
    assert query_keypoint_cap(0, 700) == 700
    assert query_keypoint_cap(0, 0) == 0


def test_the_query_keypoint_cap_comes_from_the_environment(monkeypatch) -> None:
    assert Settings(admin_token="x").query_max_keypoints == 700
    monkeypatch.setenv("WAYFINDER_QUERY_MAX_KEYPOINTS", "0")
    assert Settings(admin_token="x").query_max_keypoints == 0
    with pytest.raises(ValidationError, match="query_max_keypoints"):
        Settings(admin_token="x", query_max_keypoints=-5)


def test_the_query_quantizer_width_comes_from_the_environment(monkeypatch) -> None:
    assert Settings(admin_token="x").query_hnsw_ef_search == 16
    monkeypatch.setenv("WAYFINDER_QUERY_HNSW_EF_SEARCH", "0")
    assert Settings(admin_token="x").query_hnsw_ef_search == 0
    with pytest.raises(ValidationError, match="query_hnsw_ef_search"):
        Settings(admin_token="x", query_hnsw_ef_search=-1)
