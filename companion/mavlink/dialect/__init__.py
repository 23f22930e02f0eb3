"""Generated MAVLink dialect modules (mavgen output; do not edit, run tools/gen_dialect.py)."""
