"""Pose sources behind one interface; hardware sources each come with a recorded-file fake."""

from .base import BACKENDS, SkeletonFrame, Source, SourceError, SourceUnavailable, create_source

__all__ = ["BACKENDS", "SkeletonFrame", "Source", "SourceError", "SourceUnavailable",
           "create_source"]
