import json

from edge_omen.cli import main
from edge_omen.sim.generate import DatasetSpec, generate_dataset
from edge_omen.sim.rig import preset as sim_preset
from edge_omen.store.store import Store


def test_buffer_ls_show_export(tmp_path, capsys):
    list(generate_dataset(DatasetSpec(tmp_path / "d", 2, 31, sim_preset("tiny"), classes=("car",), keyframes=4)))
    root = tmp_path / "store"
    with Store(root, quota_bytes=10**9) as store:
        for p in sorted((tmp_path / "d").glob("*.mcap")):
            store.add_file(p, source="pack")
        store.pin("sim-31-00000", "replay", "base-1")
    flags = ["--set", f"store.root={root}", "--set", f"paths.state_dir={tmp_path}/state"]
    assert main([*flags, "buffer", "ls", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["sequence"] for r in rows] == ["sim-31-00000"] and rows[0]["chosen_by"] == "base-1"
    assert main([*flags, "buffer", "show", "sim-31-00000", "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert "car" in shown["objects"] and set(shown["motion_profiles_12_steps"]["all"]) >= {"static", "linear"}
    assert main([*flags, "buffer", "export", "sim-31-00000", "--out", str(tmp_path / "x"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (tmp_path / "x" / "sim-31-00000.mcap").exists() and out["picture"].endswith(".png")
    assert main([*flags, "buffer", "show", "sim-31-00001"]) == 66  # not in the buffer
