# trajcal's Prefect deployments: how they run. What they run on — each deployment's
# parameters, the form's defaults — comes from the city's configuration file:
#
#   make deploy TRAJCAL_CONFIG=/data/lyon/config.yaml TRAJCAL_TIMEZONE=Europe/Paris
#
# runs `trajcal deploy --config …` (flows/deploy.py), which reads the file and registers
# both deployments with one `prefect deploy --all` on a copy of this file, each deployment
# given the city's values as its parameters.
# {{ $NAME }} is read from the environment `trajcal deploy` sets:
#   TRAJCAL_CITY         the city's name, from its file (`city`)
#   TRAJCAL_TIMEZONE     the city's IANA time zone            (--timezone, default Europe/Berlin)
#   TRAJCAL_WEEKLY_CRON  when the weekly run starts, local    (--cron, default 0 3 * * 1: Monday 03:00)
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
