from cloud.cli import app

app(prog_name="python -m cloud")
