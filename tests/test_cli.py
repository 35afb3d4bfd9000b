import json

from deformernet.cli import main


def test_show_object_writes_picture_and_params(tmp_path, capsys):
    out = tmp_path / "show"
    rc = main(
        [
            "show-object",
            "--shape",
            "cylinder",
            "--stiffness",
            "1",
            "--out",
            str(out),
            "--target-vertices",
            "150",
        ]
    )
    assert rc == 0
    png = out / "object.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    params = json.loads((out / "object_params.json").read_text())
    assert params["shape"] == "cylinder" and 600 <= params["young"] <= 1400
    resolved = json.loads((out / "resolved_config.json").read_text())
    assert resolved["config"]["shape"] == "cylinder"


def test_bad_shape_is_a_clear_error(tmp_path, capsys):
    rc = main(["show-object", "--shape", "cube", "--out", str(tmp_path)])
    assert rc == 1
    assert "unknown object type 'cube'" in capsys.readouterr().err


def test_unknown_command(capsys):
    assert main(["fly"]) == 2
    assert "unknown command" in capsys.readouterr().err
