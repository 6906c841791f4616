from capcli.cli import app

if __name__ == "__main__":  # a spawned worker (evaluate --jobs) imports this module too
    app(prog_name="capcli")
