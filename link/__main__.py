from link.cli import app

app(prog_name="python -m link")
