"""Looking at runs: episode rendering (GIF / MP4 / the Brax viewer page) and the HTML report."""
