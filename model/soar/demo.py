"""`make demo`: the main job on the built-in defaults."""


def main() -> None:
    print("SOAR demo: nothing to run yet")


if __name__ == "__main__":
    main()
