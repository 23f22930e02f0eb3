"""Tools an integrator needs beside the service: sensor noise from a still recording (allan),
the accuracy a layout can reach (layout_bound), and pictures of a run (plot)."""
