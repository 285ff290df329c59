"""The wire: message definitions, the type registry with its CDR codec, and the topic table."""

from .cdr import CdrError
from .registry import REGISTRY, Message, Registry, UnknownType
from .topics import MATERIALS, TOPICS, Topic

__all__ = ["REGISTRY", "Registry", "Message", "UnknownType", "CdrError", "TOPICS", "Topic", "MATERIALS"]
