"""Exceptions of the shell: the errors a caller of the command line can fix.

Data outcomes are never exceptions (see :mod:`companion.reasons`); caller bugs inside the code
are ``ValueError``. What remains are files and settings the user gave us that we cannot use:

* :class:`ConfigError` - a settings file (YAML) is unreadable or has a missing, unknown,
  mistyped or out-of-range key; the message names the file and the key.
* :class:`InputFileError` - a data file is unreadable or malformed; the message names the
  file and, where there is one, the line and column.
* :class:`OutputFileError` - an output file cannot be created or written.
* :class:`TransportError` - the MAVLink link or the camera input cannot be opened.

``__main__`` turns every :class:`CompanionError` into a one-line message and exit status 2.
"""


class CompanionError(Exception):
    """Base of the errors the command line reports as a message, without a traceback."""


class ConfigError(CompanionError):
    """A settings file cannot be used.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    key : str or None
        The offending key (dotted for nested keys), or None for a whole-file problem.
    problem : str
        What is wrong, in words.
    """

    def __init__(self, path, key, problem):
        self.path = str(path)
        self.key = key
        self.problem = problem
        where = f"{self.path}: key '{key}'" if key is not None else self.path
        super().__init__(f"{where}: {problem}")


class InputFileError(CompanionError):
    """A data file cannot be read or is malformed.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    problem : str
        What is wrong, in words.
    line : int or None
        1-based line number (the header is line 1), or None for a whole-file problem.
    column : int or None
        1-based column (field) number within the line, or None.
    column_name : str or None
        The header name of that column, if it has one.
    """

    def __init__(self, path, problem, *, line=None, column=None, column_name=None):
        self.path = str(path)
        self.problem = problem
        self.line = line
        self.column = column
        self.column_name = column_name
        where = self.path
        if line is not None:
            where += f": line {line}"
        if column is not None:
            where += f", column {column}"
            if column_name is not None:
                where += f" ({column_name})"
        super().__init__(f"{where}: {problem}")


class OutputFileError(CompanionError):
    """An output file cannot be created, written or moved into place."""


class TransportError(CompanionError):
    """The MAVLink link or the camera input cannot be opened (address in use, no route...)."""
