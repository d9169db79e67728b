"""The project's error types; every error the package raises derives from PosenetEulerError."""

from __future__ import annotations

import os


class PosenetEulerError(Exception):
    """Base class of all posenet-euler errors."""


class PrototxtError(PosenetEulerError):
    """A .prototxt that does not parse; str() is "path:line:col: message" like a compiler."""

    def __init__(self, path: str | os.PathLike | None, line: int | None,
                 column: int | None, message: str):
        self.path = os.fspath(path) if path is not None else "<text>"
        self.line = line
        self.column = column
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.path
        if self.line is not None:
            where += f":{self.line}"
            if self.column is not None:
                where += f":{self.column}"
        return f"{where}: {self.message}"

    def __reduce__(self):
        return (type(self), (self.path, self.line, self.column, self.message))


class ModelFileError(PosenetEulerError):
    """A .caffemodel, .binaryproto, .solverstate or .h5 that is missing, truncated or corrupt."""


class NetError(PosenetEulerError):
    """A net that cannot be built (the message names the layer)."""


class ExportError(PosenetEulerError):
    """A net that cannot be exported to ONNX (the message names the layer, its type and why)."""


class DataError(PosenetEulerError):
    """Input data (LMDB, image list, HDF5 source) that cannot be read or does not fit."""


class SolverError(PosenetEulerError):
    """An invalid solver configuration or state."""


class ConfigError(PosenetEulerError):
    """Invalid command-line or configuration values."""


class UsageError(ConfigError):
    """Arguments that do not go together (the command prints its usage with this one only)."""


class TrainingStopped(PosenetEulerError):
    """A run stopped by a signal before its last iteration; the message says where it stopped,
    which snapshot it wrote and the command that resumes (exit status 130, no usage)."""


__all__ = [
    "PosenetEulerError", "PrototxtError", "ModelFileError", "NetError",
    "DataError", "SolverError", "ConfigError", "UsageError", "TrainingStopped",
]
