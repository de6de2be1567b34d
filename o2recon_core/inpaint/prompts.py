"""Text prompts for the in-painting model: "a {label}" with the right article (paper, Sec. 3.1).

Depth is in-painted with "a chair"; colour with "a chair, no background" (the authors' release),
which asks the model to leave the area around the object empty, so that dark fill can be dropped
afterwards by the mask refinement.
"""

from __future__ import annotations

import re

# Words that start with a vowel letter but a consonant sound, and the reverse.
_CONSONANT_SOUND = ("uni", "use", "usu", "uti", "eu", "one", "once", "ewe")
_VOWEL_SOUND = ("hour", "honest", "honou", "heir")


def article(word: str) -> str:
    """'a' or 'an' for `word`, by its first sound (good enough for object class names)."""
    w = word.strip().lower()
    if not w:
        return "a"
    if w.startswith(_VOWEL_SOUND):
        return "an"
    if w.startswith(_CONSONANT_SOUND):
        return "a"
    return "an" if w[0] in "aeiou" else "a"


def clean_label(label: str) -> str:
    """ScanNet raw categories use '_' or several spaces at times: 'office_chair' -> 'office chair'."""
    return re.sub(r"\s+", " ", label.replace("_", " ")).strip() or "object"


def depth_prompt(label: str) -> str:
    name = clean_label(label)
    return f"{article(name)} {name}"


def color_prompt(label: str) -> str:
    return f"{depth_prompt(label)}, no background"
