"""Running the work of one command on many machines (Ray)."""
