"""`tandem config`: floats printed short, kept exact in files; the untrained start it writes."""

from __future__ import annotations

from common.cli import main as cli_main


def test_config_prints_floats_short_and_keeps_them_exact(capsys):
    from common.config.build import to_toml
    from common.config.schema import TandemConfig

    height = TandemConfig().world.finger_height
    assert repr(height) == "0.10462500000000001"  # 0.05 + 0.05 + 0.0185 * 0.25: what is stored, unchanged
    assert cli_main(["config"]) == 0
    out = capsys.readouterr().out
    assert "finger_height = 0.104625\n" in out and "0.10462500000000001" not in out
    assert "finger_height = 0.10462500000000001" in to_toml(TandemConfig())  # files keep every bit
    assert cli_main(["config", "--fields"]) == 0
    assert "world.finger_height = 0.104625\n" in capsys.readouterr().out


def test_write_start_saves_the_untrained_discriminator_that_names_whole_polygons(tmp_path, capsys):
    """`--write-start` saves what a fresh run of the preset starts from: the polygons' templates,
    version 0. Shown each object's whole contact map (yaw 0, every cell read), it names it."""
    import numpy as np

    from common.agents.discriminators import CNNDiscriminator
    from common.config.build import build_config
    from common.sim.grid import CONTACT, FREE
    from common.sim.objects import load_object_set
    from common.training.geometric_prior import geometric_contact_probability

    assert cli_main(["config", "--preset", "posemix-shifts-dense", "--write-start", str(tmp_path)]) == 0
    assert "untrained posemix-shifts discriminator" in capsys.readouterr().out
    objects = load_object_set("reference")
    judge = CNNDiscriminator.from_checkpoint(str(tmp_path / "discriminator.pt"), objects, device="cpu")
    assert judge.meta.version == 0 and judge.meta.steps == 0
    assert judge.meta.extra["untrained_start"] == "geometry"
    maps = geometric_contact_probability(objects, build_config("posemix-shifts-dense").world)
    grids = np.where(maps > 0.5, CONTACT, FREE).astype(np.uint8)[:, None]
    assert list(judge.predict_proba(grids).argmax(axis=1)) == list(range(objects.num_classes))
