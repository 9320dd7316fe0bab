"""The one exception type of bad input files."""

import re

_LINE_BREAKS = re.compile(r"\s*[\r\n\v\f\x1c-\x1e\x85\u2028\u2029]+\s*")


def _one_line(text) -> str:
    return _LINE_BREAKS.sub(" ", str(text)).strip()


class InputError(ValueError):
    """Bad input: the message names the file, the field and the problem, on one line."""

    def __init__(self, path, problem: str, field: str | None = None):
        self.path = str(path)
        self.field = field
        self.problem = _one_line(problem)
        where = f"{self.path}: {field}: " if field else f"{self.path}: "
        super().__init__(_one_line(where + self.problem))
