from capcli.cli import app

app(prog_name="capcli")
