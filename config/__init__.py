"""The configuration the project ships: pipeline graphs, scenarios, tuned controller gains.

Installed as the package ``vbt_config`` (see pyproject.toml), so that an installed copy of the
project finds the same files as a checkout. ``CONFIG_DIR`` is this folder.
"""

from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent
