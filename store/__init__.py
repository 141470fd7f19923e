"""Layer 3: drive folders and data folders on disk. One reader and one writer of each, atomic
files, one checksum policy. Imports geometry and radar, never db: where a data folder is found
from a DB URL, the caller passes the path."""
