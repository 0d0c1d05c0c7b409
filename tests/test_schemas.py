import json
from pathlib import Path

import pytest

from rt_estimator.bus.messages import MESSAGE_TYPES, json_schema, schema_text
from rt_estimator.cli.main import main
from rt_estimator.estimation.calibration import RigCalibration

SCHEMAS = Path(__file__).resolve().parent.parent / "schemas"


@pytest.mark.parametrize("kind", (*MESSAGE_TYPES, RigCalibration), ids=lambda t: t.__name__)
def test_committed_schema_matches_code(kind):
    path = SCHEMAS / f"{kind.__name__}.json"
    assert path.exists(), f"{path} missing: run `rt-estimator schemas`"
    assert path.read_text() == schema_text(kind), f"{path} is stale: run `rt-estimator schemas`"


@pytest.mark.parametrize("kind", MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_schema_root_is_an_object(kind):
    s = json_schema(kind)
    assert s["type"] == "object" and "$ref" not in s
    assert s["title"] == kind.__name__
    # every nested reference still resolves inside the lifted document
    text = json.dumps(s)
    for name in s.get("$defs", {}):
        assert f'"#/$defs/{name}"' in text


def test_check_detects_drift_and_regenerates(tmp_path, capsys):
    assert main(["schemas", "--out", str(tmp_path)]) == 0
    assert main(["schemas", "--out", str(tmp_path), "--check"]) == 0
    victim = tmp_path / "MarkerFrame.json"
    victim.write_text("{}\n")
    assert main(["schemas", "--out", str(tmp_path), "--check"]) == 1
    assert "MarkerFrame.json: out of date" in capsys.readouterr().out
    assert main(["schemas", "--out", str(tmp_path)]) == 0
    assert victim.read_text() == schema_text(MESSAGE_TYPES[0])
