"""Ingesters: one module per source format, all writing through data.writer.DatasetWriter."""
