"""Config fields in reference units that a graph converts to its data's own (dagpipe.model.units)."""

from __future__ import annotations

import json

import pytest

import dagpipe
from dagpipe import load_graph
from dagpipe.cli import main
from dagpipe.errors import GraphError, InputError
from dagpipe.model.dataset import expand_frames
from dagpipe.model.units import Scaled, convert, split_pinned
from tests.conftest import write
from tests.toy_stages import WindowsConfig

GRID = """
name: grid
nodes:
  grid: {stage: toy_grid, config: {width: 32, reference_width: 64}}
  windows: {stage: toy_windows, inputs: {numbers: grid}}
"""


class TestConvert:
    @pytest.mark.parametrize(
        "value, factor, expected", [(7, 0.5, 3), (11, 0.5, 5), (5, 0.5, 3), (7, 0.25, 3), (7, 2.0, 15), (6.0 / 0.5, 0.5, 7)]
    )
    def test_odd_windows_stay_odd(self, value, factor, expected):
        assert convert(value, factor, Scaled("px", rounding="odd", minimum=3)) == expected

    @pytest.mark.parametrize("value, factor, expected", [(15, 0.5, 8), (25, 0.5, 13), (4, 0.5, 2), (15, 0.03, 1), (0, 0.5, 0), (3, 2.0, 6)])
    def test_radii_round_half_up_and_keep_a_pixel(self, value, factor, expected):
        assert convert(value, factor, Scaled("px", rounding="int", minimum=1)) == expected

    def test_areas_scale_by_the_square_and_lengths_are_not_rounded(self):
        assert convert(100, 0.5, Scaled("px", power=2, rounding="int", minimum=1)) == 25
        assert convert(7.0, 0.5, Scaled("px")) == 3.5


class TestPinned:
    def test_a_value_written_with_its_unit_is_pinned(self):
        values, pinned = split_pinned(WindowsConfig, {"window": "9px", "radius": "2 px", "radii": ["7px", "3px"], "plain": 5})
        assert values == {"window": 9, "radius": 2, "radii": [7, 3], "plain": 5} and pinned == {"window", "radius", "radii"}

    def test_a_list_half_pinned_is_refused_by_validation(self, tmp_path):
        path = write(tmp_path / "g.yaml", GRID)
        with pytest.raises(GraphError) as info:
            load_graph(path, {"windows.radii": ["7px", 3]})
        assert "field 'radii.0'" in str(info.value) and "'7px'" in str(info.value)


class TestGraphs:
    def test_fields_convert_by_the_sources_width(self, tmp_path):
        node = load_graph(write(tmp_path / "g.yaml", GRID)).nodes["windows"]
        assert (node.config.window, node.config.radius, node.config.area, node.config.bandwidth) == (3, 2, 25, 3.5)
        assert node.config.plain == 5 and node.scales == {"px": 0.5}
        assert (node.declared.window, node.declared.radius) == (7, 4)

    def test_the_stage_sees_the_converted_values_and_run_json_records_both(self, tmp_path, cache_dir):
        path = write(tmp_path / "g.yaml", GRID)
        out = tmp_path / "out"
        assert main(["run", str(path), "--cache", str(cache_dir), "--out", str(out), "-q", "--set", "windows.radius=3px"]) == 0
        seen = dagpipe.run(load_graph(path, {"windows.radius": "3px"}), cache=cache_dir).output("windows").values
        assert (seen["window"], seen["radius"], seen["area"], seen["bandwidth"]) == (3, 3, 25, 3.5)
        record = next(s for s in json.loads((out / "run.json").read_text())["stages"] if s["id"] == "windows")
        assert record["config"]["window"] == 3 and record["config"]["radius"] == 3  # pinned: as given
        assert record["declared"] == {"window": 7, "area": 100, "bandwidth": 7.0} and record["scales"] == {"px": 0.5}
        assert record["pinned"] == ["radius"]

    def test_the_cache_key_holds_the_converted_values(self, tmp_path, cache_dir):
        """15 reference px at half size and 8 px pinned are the same computation: one entry."""
        path = write(tmp_path / "g.yaml", GRID)
        first = dagpipe.run(load_graph(path, {"windows.radius": 4}), cache=cache_dir)
        second = dagpipe.run(load_graph(path, {"windows.radius": "2px"}), cache=cache_dir)
        assert first.keys["windows"] == second.keys["windows"] and second.status["windows"] == "cached"
        full = dagpipe.run(load_graph(path, {"grid.width": 64}), cache=cache_dir)
        assert full.keys["windows"] != first.keys["windows"] and full.output("windows").values["radius"] == 4

    def test_without_a_reference_the_values_are_the_datas_own(self, tmp_path):
        node = load_graph(write(tmp_path / "g.yaml", GRID), {"grid.reference_width": None}).nodes["windows"]
        assert node.config.window == 7 and node.declared is None

    def test_each_frame_of_a_dataset_converts_by_its_own_size(self, tmp_path):
        graph = load_graph(write(tmp_path / "g.yaml", GRID), {"grid.widths": [64, 32, 16]})
        assert graph.nodes["windows"].unresolved is not None  # the dataset's width is its frames'
        frames = expand_frames(graph)
        assert [f.graph.nodes["windows"].config.radius for f in frames] == [4, 2, 1]
        assert all(f.graph.nodes["windows"].unresolved is None for f in frames)

    def test_a_node_whose_conversion_is_unknown_does_not_run(self, tmp_path, cache_dir):
        graph = load_graph(write(tmp_path / "g.yaml", GRID), {"grid.unknown": True})
        with pytest.raises(InputError) as info:
            dagpipe.run(graph, cache=cache_dir)
        assert "node 'windows'" in str(info.value) and "cannot tell yet" in str(info.value)
        # pinned, it runs
        pinned = {f"windows.{k}": f"{v}px" for k, v in (("window", 7), ("radius", 4), ("area", 100), ("bandwidth", 7.0))}
        assert dagpipe.run(load_graph(graph.file, {"grid.unknown": True, **pinned}), cache=cache_dir).status["windows"] == "ran"

    def test_two_nodes_that_disagree_on_a_unit_are_refused(self, tmp_path):
        text = GRID + "  other: {stage: toy_grid, config: {width: 64, reference_width: 64}}\n"
        with pytest.raises(GraphError) as info:
            load_graph(write(tmp_path / "g.yaml", text))
        assert "nodes 'grid' and 'other' convert 'px' differently" in str(info.value)

    def test_a_value_that_converts_out_of_range_names_the_field(self, tmp_path, capsys):
        path = write(tmp_path / "g.yaml", GRID)
        assert main(["validate", str(path), "--set", "grid.width=256", "--set", "windows.radius=40"]) == 2
        err = capsys.readouterr().err
        assert "node 'windows'" in err and "field 'radius'" in err and "40 becomes 160" in err and "Traceback" not in err

    def test_data_that_changed_since_the_graph_was_built_is_refused(self, tmp_path, cache_dir):
        """A notebook keeps a graph while the source's file is rewritten at another size: the other nodes'
        fields were converted for the old one."""
        width = write(tmp_path / "width.txt", "32")
        graph = load_graph(write(tmp_path / "g.yaml", GRID), {"grid.width_file": str(width)})
        assert dagpipe.run(graph, cache=cache_dir).output("windows").values["radius"] == 2
        width.write_text("64")
        with pytest.raises(InputError) as info:
            dagpipe.run(graph, cache=cache_dir)
        assert "node 'grid'" in str(info.value) and "data changed since the graph was built" in str(info.value)
        assert dagpipe.run(load_graph(graph.file, {"grid.width_file": str(width)}), cache=cache_dir).output("windows").values["radius"] == 4

    def test_a_value_given_below_the_minimum_stays(self, tmp_path):
        """A 1x1 window is below the converted windows' least (3) but the user's to give: not raised."""
        for width in (64, 32):
            assert (
                load_graph(write(tmp_path / "g.yaml", GRID), {"grid.width": width, "windows.window": 1}).nodes["windows"].config.window == 1
            )

    def test_a_small_frame_converts_to_the_fields_least_value(self, tmp_path):
        node = load_graph(write(tmp_path / "g.yaml", GRID), {"grid.width": 4}).nodes["windows"]
        assert node.config.area == 2 and node.config.window == 3 and node.config.radius == 1
