"""``python -m whleaper.wire``: rewrites the generated sections of docs/protocol.md."""

from whleaper.wire.messages import write_protocol_doc

write_protocol_doc()
