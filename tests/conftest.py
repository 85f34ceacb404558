from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"


@pytest.fixture(scope="session")
def robot():
    from candiag.model import load_model

    return load_model(MODELS / "robot.yaml")
