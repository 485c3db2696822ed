"""Terminal text: a styled label before plain text. The CLI's consoles read no markup, so a name from the database,
a TOML file or a flag (``[/]``, ``[link=…]``) prints as written; the label's style is set here, not in markup."""

from __future__ import annotations

from rich.text import Text


def labelled(label: str, style: str, text: str = "") -> Text:
    """``label`` in ``style``, then a space and ``text`` printed exactly as given."""
    return Text.assemble((label, style), f" {text}" if text else "")
