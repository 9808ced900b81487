"""Prompts as the deployment code takes them: a user message, or a list of chat messages."""

from __future__ import annotations

Prompt = str | list[dict[str, str]]
"""A user message (``str``) or chat messages (``[{"role": ..., "content": ...}, ...]``)."""


def as_messages(prompt: Prompt) -> list[dict[str, str]]:
    """Chat messages for ``prompt``; ``ValueError`` when it is neither a string nor role/content dicts."""
    if isinstance(prompt, str):
        return [{"role": "user", "content": prompt}]
    if (
        isinstance(prompt, list)
        and prompt
        and all(
            isinstance(m, dict) and isinstance(m.get("role"), str) and isinstance(m.get("content"), str)
            for m in prompt
        )
    ):
        return prompt
    raise ValueError(
        f"a prompt must be a string or a non-empty list of {{'role': str, 'content': str}} dicts; got {prompt!r:.120}"
    )
