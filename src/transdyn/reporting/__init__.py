"""What a run shows: figures, the HTML report, the docs' results page."""
