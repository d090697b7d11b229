"""Suite wiring: the ``fault`` marker gathers the bad-input and fault suite (``python -m pytest -m fault``).

It is every test of the CLI contract and of the dataset files (truncated, bit-flipped, foreign and
edited MCAPs, interrupted and killed writers), and the refusal, interruption and resume tests that
live beside the code they exercise.
"""

from __future__ import annotations

import pytest

FAULT_FILES = frozenset({"test_cli_contract.py", "test_data_files.py"})
FAULT_TESTS = frozenset(
    {
        "test_bad_input_exits_2_with_one_line",
        "test_missing_extra_is_one_line",
        "test_quantile_threshold_ignores_non_finite_scores_and_refuses_bad_shares",
        "test_invalid_action_is_refused",
        "test_step_after_the_end_raises_until_reset",
        "test_a_dense_street_resets_for_every_seed_and_a_too_dense_one_fails_at_construction",
        "test_a_method_refuses_checkpoints_it_does_not_use_and_needs_its_own",
        "test_ray_options_are_checked_in_one_line",
        "test_a_killed_sweep_resumes_on_the_other_backend",
        "test_a_user_error_in_a_ray_task_is_the_local_one",
        "test_a_second_writer_is_refused_in_one_line_and_a_dead_owner_is_taken_over",
        "test_a_sweep_log_that_is_not_one_is_kept_aside_and_a_new_log_started",
        "test_resume_equals_uninterrupted",
        "test_resume_refuses_state_of_another_run",
        "test_resume_never_follows_a_path_or_unpickles",
        "test_ensemble_resume_equals_uninterrupted",
        "test_mismatched_parents_are_refused",
        "test_wrong_kind_schema_and_non_checkpoints_are_refused",
        "test_flow_resume_equals_uninterrupted",
        "test_ldm_resume_equals_uninterrupted",
        "test_failed_write_leaves_no_file",
        "test_refusals_name_the_problem",
        "test_small_and_bad_inputs",
        "test_a_minari_export_holds_its_dataset_and_a_failed_one_leaves_no_directory",
    }
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    del config
    for item in items:
        name = getattr(item, "originalname", item.name)
        if item.path.name in FAULT_FILES or name in FAULT_TESTS:
            item.add_marker(pytest.mark.fault)
