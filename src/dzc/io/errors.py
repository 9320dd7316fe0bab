"""The one exception type of bad input files."""


class InputError(ValueError):
    """Bad input: the message names the file, the field and the problem, on one line."""

    def __init__(self, path, problem: str, field: str | None = None):
        self.path = str(path)
        self.field = field
        self.problem = problem
        where = f"{self.path}: {field}: " if field else f"{self.path}: "
        super().__init__(where + problem)
