"""The head's vocabulary: the status enums are the .msg files' constants, defined once."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from polsun_core.head import ChannelStatus, EstimateStatus, status_label

MSG = Path(__file__).resolve().parents[2] / "src" / "polsun_msgs" / "msg"
CONSTANT = re.compile(r"^uint8\s+STATUS_(\w+)\s*=\s*(\d+)", re.M)


def msg_constants(name: str) -> dict[str, int]:
    return {key: int(value) for key, value in CONSTANT.findall((MSG / f"{name}.msg").read_text())}


@pytest.mark.parametrize(("msg", "enum"), [("SensorChannels", ChannelStatus),
                                           ("SunEstimate", EstimateStatus)])
def test_status_enums_are_the_message_constants(msg, enum):
    assert msg_constants(msg) == {member.name: member.value for member in enum}


def test_status_labels_name_known_codes_and_number_unknown_ones():
    assert [status_label(s) for s in EstimateStatus] == ["ok", "degenerate", "insufficient",
                                                        "ambiguous"]
    assert status_label(17) == "17"
