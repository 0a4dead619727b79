"""The RADEC variant of test_track_realsky.py (astrometric RA/Dec, ``REFERENCE_FRAME = GCRF``): the
same tests on a TDM written with ``tdm write --kind radec``."""
from __future__ import annotations

import pytest

pytest.importorskip("hpgm_ros.scenarios.realsky")

from test_track_realsky import (  # noqa: E402,F401  (the tests collected here again)
    make_run,
    test_oem_parses_with_oem_and_ccsds_ndm,
    test_the_file_says_its_angle_pair_and_frame,
    test_track_equals_an_in_process_session,
    test_track_is_close_to_a_session_on_the_scenarios_own_angles,
    test_truth_inside_at_every_oem_epoch,
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_run("radec", tmp_path_factory)
