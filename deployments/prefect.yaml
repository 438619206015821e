# trajcal's Prefect deployments. Register them from the repository root with `make deploy`
# (it runs `prefect --no-prompt deploy --all --prefect-file deployments/prefect.yaml`).
#
# {{ $NAME }} is read from the environment when the deployments are registered; `make deploy`
# sets the defaults:
#   TRAJCAL_CITY      city name (runs, tags, folders)            adlershof-twin
#   TRAJCAL_CITY_DIR  the city's folder, absolute                <repo>/demo/twin
#                     input/trips.parquet, input/counts.parquet, input/network.net.xml,
#                     input/partitions/date=YYYY-MM-DD/*.parquet (the weekly feed)
#   TRAJCAL_TIMEZONE  the city's IANA time zone                  Europe/Berlin
#   TRAJCAL_WEEKLY_CRON  when the weekly run starts, local time  0 3 * * 1 (Monday 03:00)
#
# No pull section: Prefect's default pull step starts every run in the folder `prefect deploy`
# ran in (the repository root), where the entrypoints resolve.
name: trajcal
prefect-version: 3.9.4

deployments:
  - name: trajcal-calibrate
    description: Calibrate a city's SUMO meso model from its probe trajectories and link counts.
    entrypoint: flows/calibrate.py:calibrate
    tags: ["{{ $TRAJCAL_CITY }}"]
    work_pool:
      name: trajcal-pool
    # One run of a city at a time; a run started meanwhile waits for the slot.
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE
    # The form's defaults; "Custom run" in the UI edits any of them.
    parameters:
      config:
        trips: "{{ $TRAJCAL_CITY_DIR }}/input/trips.parquet"
        counts: "{{ $TRAJCAL_CITY_DIR }}/input/counts.parquet"
        network: "{{ $TRAJCAL_CITY_DIR }}/input/network.net.xml"
        output_dir: "{{ $TRAJCAL_CITY_DIR }}/run"
        result_storage: "{{ $TRAJCAL_CITY_DIR }}/.trajcal-cache"
        city: "{{ $TRAJCAL_CITY }}"

  - name: trajcal-weekly
    description: Recalibrate the city every week on its latest trips, warm-started from last week.
    entrypoint: flows/weekly.py:weekly_recalibration
    tags: ["{{ $TRAJCAL_CITY }}", "weekly"]
    work_pool:
      name: trajcal-pool
    concurrency_limit:
      limit: 1
      collision_strategy: ENQUEUE
    schedules:
      - cron: "{{ $TRAJCAL_WEEKLY_CRON }}"
        timezone: "{{ $TRAJCAL_TIMEZONE }}"
        active: true
    parameters:
      config:
        city: "{{ $TRAJCAL_CITY }}"
        timezone: "{{ $TRAJCAL_TIMEZONE }}"
        partitions_dir: "{{ $TRAJCAL_CITY_DIR }}/input/partitions"
        counts: "{{ $TRAJCAL_CITY_DIR }}/input/counts.parquet"
        network: "{{ $TRAJCAL_CITY_DIR }}/input/network.net.xml"
        root_dir: "{{ $TRAJCAL_CITY_DIR }}/weeks"
        result_storage: "{{ $TRAJCAL_CITY_DIR }}/.trajcal-cache"
        weeks: 4
