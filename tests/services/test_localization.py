"""services.localization: the localizer configuration comes from the settings."""

from __future__ import annotations

from dataclasses import replace

import pytest
from pydantic import ValidationError

from app.config import Settings
from app.services.localization import localizer_config, query_keypoint_cap
from app.vision.localizer import PRESETS


def test_defaults_are_the_default_preset_on_the_servers_threads() -> None:
    default = PRESETS["default"]
    settings = Settings(admin_token="x")
    assert localizer_config(settings) == replace(default, verify=replace(default.verify, workers=settings.cpu_workers))
    assert localizer_config(Settings(admin_token="x", cpu_workers=3)).verify.workers == 3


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


def test_the_status_floors_come_from_the_environment(monkeypatch) -> None:
    from app.services.localization import decide
    from app.vision.confidence import Evidence

    # p = sigmoid(log1p(best_inliers) - 3): 0.61 at 30 inliers, over the 0.5 to be localized.
    calibration = {"verified": {"mean": [0.0] * 8, "scale": [1.0] * 8, "weights": [1, 0, 0, 0, 0, 0, 0, 0],
                                "bias": -3.0},
                   "look_alikes": {"stairs": [20, 30, 40, 50], "lobby": []}}
    evidence = Evidence(best_inliers=30)

    def status(tag: str) -> str:
        settings = Settings(admin_token="x")
        return decide(settings, localizer_config(settings), evidence, True, tag, calibration)[0]

    defaults = Settings(admin_token="x")
    assert (defaults.localized_min_inliers, defaults.look_alike_percentile, defaults.unprobed_min_inliers) == (22, 75, 34)
    # The lobby was never mistaken (22), the stairs' 75th percentile is 42.5, the atrium was not probed (34).
    assert [status(t) for t in ("lobby", "stairs", "atrium")] == ["localized", "uncertain", "uncertain"]
    monkeypatch.setenv("WAYFINDER_LOOK_ALIKE_PERCENTILE", "25")  # 27.5: 30 inliers are enough
    monkeypatch.setenv("WAYFINDER_UNPROBED_MIN_INLIERS", "30")
    assert [status(t) for t in ("lobby", "stairs", "atrium")] == ["localized", "localized", "localized"]
    monkeypatch.setenv("WAYFINDER_LOCALIZED_MIN_INLIERS", "31")  # the base lifts every floor
    assert [status(t) for t in ("lobby", "stairs", "atrium")] == ["uncertain", "uncertain", "uncertain"]
    with pytest.raises(ValidationError, match="look_alike_percentile"):
        Settings(admin_token="x", look_alike_percentile=101)
    with pytest.raises(ValidationError, match="unprobed_min_inliers"):
        Settings(admin_token="x", unprobed_min_inliers=-1)
