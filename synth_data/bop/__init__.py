"""The BOP dataset format: scenes read and written, and BOP-format tracking sequences rendered."""
