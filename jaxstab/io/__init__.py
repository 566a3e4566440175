"""Files: scene files (TOML) read into scenes."""
