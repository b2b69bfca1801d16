"""hexapose.replay: the MCAP log format (record, read, recover, replay)."""
