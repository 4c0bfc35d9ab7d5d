"""The calibration section of report.md: rendered from the rows, replaced in place, never duplicated."""

from sinusim.controller.models.plant import ArmParams
from sinusim.controller.simulation.reproduction import BenefitRow, IdentificationRow
from sinusim.server.report import BENEFIT_FILE, benefit_markdown, put_benefit_section


def _rows(rmsd_identified: float) -> tuple[list[BenefitRow], list[IdentificationRow]]:
    f = (1.3, 0.7, 1.3, 1.3, 0.7)
    sweep = [IdentificationRow((1.0,) * 5, ArmParams(), False, 1.8, 4.9e4, 4.0, 99.8),
             IdentificationRow(f, ArmParams().scaled(f), True, 0.0, 0.01, 0.3, 99.7)]
    rows = [BenefitRow(f, p, True, 0.0, 0.3, 0.30, rmsd_identified, 0.28) for p in ("slow", "fast")]
    return rows, sweep


def test_section_is_appended_once_then_replaced(tmp_path):
    report = tmp_path / "report.md"
    report.write_text("# SinuSim reproduction report\n\n## Figures\n\nfig\n")
    rows, sweep = _rows(0.25)
    put_benefit_section(tmp_path, benefit_markdown(rows, sweep, command="cmd", controller="qmm-du-rt",
                                                   calibration_s=30))
    text = report.read_text()
    assert text.startswith("# SinuSim reproduction report\n\n## Figures") and "| slow | 0.300 | 0.250 | 0.280 |" in text
    assert "1 of 2 converged" in text and "> 1000" in text and "identified better in 2 of 2" in text
    rows, sweep = _rows(0.35)
    put_benefit_section(tmp_path, benefit_markdown(rows, sweep, command="cmd", controller="qmm-du-rt",
                                                   calibration_s=30))
    text = report.read_text()
    assert text.count("## Per-trainee arm calibration") == 1
    assert "0.350" in text and "0.250" not in text and "identified better in 0 of 2" in text
    assert (tmp_path / BENEFIT_FILE).read_text() in text
