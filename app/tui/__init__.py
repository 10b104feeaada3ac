"""The Textual application: one screen per mode (record, mask, train, deploy)."""
