"""``python -m slackrl.cli``: the same commands as ``slackrl``."""

import sys

from slackrl.cli import app

sys.exit(app())
