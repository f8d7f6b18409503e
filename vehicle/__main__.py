from vehicle.cli import app

app(prog_name="python -m vehicle")
