// Data layer: ReplayBuffer over DP3 zarr stores, SequenceSampler windows against an independent Python
// version of DP3's rule (gen_zarr.py), the episode split, farthest point sampling against numpy, box crop.
#include <gtest/gtest.h>

#include <set>
#include <string>

#include "forediff/data/point_cloud.hpp"
#include "forediff/data/replay_buffer.hpp"
#include "forediff/data/sequence_sampler.hpp"
#include "zarr_test_util.hpp"

using namespace forediff;
using zarr_test::golden_dir;
using zarr_test::load_golden;
using zarr_test::ScratchDir;
using zarr_test::tensors_equal;

namespace {

template <class F>
void expect_error(F&& f, std::initializer_list<std::string> parts) {
  try {
    f();
    ADD_FAILURE() << "expected forediff::Error";
  } catch (const Error& e) {
    const std::string msg = e.what();
    for (const auto& p : parts)
      EXPECT_NE(msg.find(p), std::string::npos) << "message '" << msg << "' lacks '" << p << "'";
  }
}

// The raw store works whether or not libblosc is present.
std::string dp3_store() { return golden_dir() + (blosc_available() ? "/dp3_blosc.zarr" : "/dp3_raw.zarr"); }

}  // namespace

TEST(ReplayBuffer, LoadsDp3Store) {
  const auto rb = ReplayBuffer<float>::load(dp3_store());
  EXPECT_EQ(rb.keys(), (std::vector<std::string>{"action", "point_cloud", "state"}));
  EXPECT_EQ(rb.n_episodes(), 3);
  EXPECT_EQ(rb.n_frames(), 250);
  EXPECT_EQ(rb.episode_ends(), (std::vector<int64_t>{80, 170, 250}));
  EXPECT_EQ(rb.episode_lengths(), (std::vector<int64_t>{80, 90, 80}));
  EXPECT_EQ(rb.episode_range(1), (std::pair<int64_t, int64_t>{80, 170}));
  EXPECT_TRUE(tensors_equal(rb["point_cloud"], load_golden<float>("dp3/point_cloud")));
  EXPECT_TRUE(tensors_equal(rb["state"], load_golden<float>("dp3/state")));
  EXPECT_TRUE(tensors_equal(rb.episode("action", 2).contiguous(),
                            load_golden<float>("dp3/action").narrow(0, 170, 80).contiguous()));
  expect_error([&] { rb["img"]; }, {"no key 'img'", "action, point_cloud, state"});
  expect_error([&] { rb.episode_range(3); }, {"episode 3"});

  const auto custom = ReplayBuffer<double>::load(dp3_store(), {"img", "depth"});
  EXPECT_EQ(custom.keys(), (std::vector<std::string>{"depth", "img"}));
  EXPECT_TRUE(tensors_equal(custom["img"], load_golden<double>("dp3/img")));
  const auto all = ReplayBuffer<float>::load(dp3_store(), {});
  EXPECT_EQ(all.keys().size(), 5u);
  expect_error([&] { ReplayBuffer<float>::load(dp3_store(), {"velocity"}); }, {"no array 'velocity'"});
}

TEST(ReplayBuffer, ValidatesEpisodeEndsAndLengths) {
  ScratchDir tmp("data_rb");
  ZarrWriteOptions opt;
  opt.compressor = ZarrCompressor::none();
  auto make = [&](const std::string& name, std::vector<int64_t> ends, int64_t state_frames,
                  int64_t action_frames) {
    const std::string store = tmp / name;
    const ZarrGroup root = ZarrGroup::create(store);
    root.create_group("data").create_array("state", Tensor<float>({state_frames, 3}), opt);
    root.create_group("data").create_array("action", Tensor<float>({action_frames, 2}), opt);
    root.create_group("meta").create_array(
        "episode_ends", Tensor<int64_t>::from_vector({static_cast<int64_t>(ends.size())}, ends), opt);
    return store;
  };
  EXPECT_NO_THROW(ReplayBuffer<float>::load(make("ok", {4, 4, 10}, 10, 10), {"state", "action"}));
  expect_error(
      [&] {
        ReplayBuffer<float>::load(make("dec", {4, 3, 10}, 10, 10), {"state"});
      },
      {"non-decreasing", "episode_ends[1] = 3"});
  expect_error(
      [&] {
        ReplayBuffer<float>::load(make("last", {4, 9}, 10, 10), {"state"});
      },
      {"'state' has 10 frames", "last episode end is 9"});
  expect_error(
      [&] {
        ReplayBuffer<float>::load(make("len", {4, 10}, 10, 11), {"state", "action"});
      },
      {"'action' has 11 frames"});
  expect_error([&] { ReplayBuffer<float>::load(tmp / "missing"); }, {"not a zarr group"});
}

TEST(SequenceSampler, WindowsMatchIndependentPythonRule) {
  const auto& spec = zarr_test::expected_json().at("sampler");
  const std::vector<bool> mask = spec.at("episode_mask").get<std::vector<bool>>();
  const auto rb = ReplayBuffer<float>::load(golden_dir() + "/sampler.zarr");
  ASSERT_EQ(rb.n_episodes(), 6);
  int case_index = 0;
  for (const auto& c : spec.at("cases")) {
    const int64_t h = c.at("horizon"), pb = c.at("pad_before"), pa = c.at("pad_after");
    const Tensor<int64_t> frames = load_golden<int64_t>("sampler/frames_" + std::to_string(case_index));
    const SequenceSampler<float> sampler(rb, h, pb, pa, mask);
    ASSERT_EQ(sampler.size(), frames.size(0)) << "case " << case_index;
    for (int64_t i = 0; i < sampler.size(); ++i) {
      const auto s = sampler.sample(i);
      for (const std::string key : {"state", "action", "point_cloud"}) {
        const Tensor<float>& src = rb[key];
        Shape want_shape = src.shape();
        want_shape[0] = h;
        Tensor<float> want(want_shape);
        for (int64_t r = 0; r < h; ++r) want.select(0, r).copy_(src.select(0, frames.at({i, r})));
        ASSERT_TRUE(tensors_equal(s.at(key), want))
            << "case " << case_index << " window " << i << " key " << key;
      }
    }
    ++case_index;
  }
  // DP3's setting, compared to the windows numpy gathered directly.
  const auto dp3 = SequenceSampler<float>::for_policy(rb, 16, 2, 8, mask, {"state", "action"});
  const Tensor<float> state_w = load_golden<float>("sampler/state_windows_0");
  const Tensor<float> action_w = load_golden<float>("sampler/action_windows_0");
  ASSERT_EQ(dp3.size(), state_w.size(0));
  for (int64_t i = 0; i < dp3.size(); ++i) {
    const auto s = dp3.sample(i);
    EXPECT_EQ(s.size(), 2u);
    EXPECT_TRUE(tensors_equal(s.at("state"), state_w.select(0, i).contiguous())) << i;
    EXPECT_TRUE(tensors_equal(s.at("action"), action_w.select(0, i).contiguous())) << i;
  }
}

TEST(SequenceSampler, Dp3WindowCountAndPaddingLayout) {
  // One 200-step MetaWorld episode, horizon 16, To 2, Ta 8: starts -1 .. 191, 193 windows.
  const std::vector<SequenceWindow> w = create_sequence_indices({200}, 16, {true}, 1, 7);
  ASSERT_EQ(w.size(), 193u);
  EXPECT_EQ(w.front().buffer_start, 0);
  EXPECT_EQ(w.front().buffer_end, 15);
  EXPECT_EQ(w.front().sample_start, 1);
  EXPECT_EQ(w.front().sample_end, 16);
  EXPECT_EQ(w.back().buffer_start, 191);
  EXPECT_EQ(w.back().buffer_end, 200);
  EXPECT_EQ(w.back().sample_start, 0);
  EXPECT_EQ(w.back().sample_end, 9);
  // Pads beyond sequence_length - 1 are clamped, as in DP3.
  EXPECT_EQ(create_sequence_indices({10}, 4, {true}, 9, 9).size(),
            create_sequence_indices({10}, 4, {true}, 3, 3).size());
  expect_error(
      [] {
        create_sequence_indices({5, 10}, 4, {true});
      },
      {"episode_mask has 1 entries for 2 episodes"});
  expect_error([] { create_sequence_indices({5, 3}, 4, {true, true}); }, {"non-decreasing"});
}

TEST(EpisodeSplit, ValCountFollowsDp3Rounding) {
  for (const auto& c : zarr_test::expected_json().at("val_mask")) {
    const int64_t n = c.at("n_episodes");
    const double ratio = c.at("val_ratio");
    const int64_t want = c.at("n_val");
    for (uint64_t seed : {0u, 1u, 42u}) {
      const std::vector<bool> m = get_val_mask(n, ratio, seed);
      ASSERT_EQ(static_cast<int64_t>(m.size()), n);
      EXPECT_EQ(std::count(m.begin(), m.end(), true), want) << "n " << n << " ratio " << ratio;
    }
  }
}

TEST(EpisodeSplit, SeededChoiceAndDownsampling) {
  EXPECT_EQ(get_val_mask(50, 0.2, 3), get_val_mask(50, 0.2, 3));
  std::set<std::vector<bool>> distinct;
  for (uint64_t seed = 0; seed < 10; ++seed) distinct.insert(get_val_mask(50, 0.2, seed));
  EXPECT_GT(distinct.size(), 5u);

  const EpisodeSplit s = split_episodes(10, 0.1, 0);
  EXPECT_EQ(std::count(s.val_mask.begin(), s.val_mask.end(), true), 1);
  EXPECT_EQ(std::count(s.train_mask.begin(), s.train_mask.end(), true), 9);
  // Downsampled training episodes are a subset of the full training set; the rest validates.
  const EpisodeSplit d = split_episodes(10, 0.1, 0, 4);
  EXPECT_EQ(std::count(d.train_mask.begin(), d.train_mask.end(), true), 4);
  for (size_t i = 0; i < 10; ++i) {
    if (d.train_mask[i]) {
      EXPECT_TRUE(s.train_mask[i]);
    }
    EXPECT_NE(d.train_mask[i], d.val_mask[i]);
  }
  EXPECT_EQ(downsample_mask({true, false, true}, 5), (std::vector<bool>{true, false, true}));
  EXPECT_EQ(downsample_mask({true, false, true}, std::nullopt), (std::vector<bool>{true, false, true}));
  EXPECT_EQ(get_val_mask(4, 0.0), std::vector<bool>(4, false));
}

TEST(PointCloud, FarthestPointSamplingMatchesNumpy) {
  const auto& meta = zarr_test::expected_json().at("fps");
  for (const std::string name : {"random", "ties", "padded", "exact"}) {
    const int64_t k = meta.at(name).at("k");
    const Tensor<float> input = load_golden<float>("fps/" + name + "_input");
    const Tensor<float> want = load_golden<float>("fps/" + name + "_output");
    EXPECT_TRUE(tensors_equal(farthest_point_sample(input, k), want)) << name;
    EXPECT_TRUE(tensors_equal(farthest_point_sample(input.to<double>(), k), want.to<double>())) << name;
    if (meta.at(name).at("has_indices").get<bool>()) {
      const std::vector<int64_t> idx = load_golden<int64_t>("fps/" + name + "_indices").to_vector();
      EXPECT_EQ(farthest_point_sample_indices(input, k), idx) << name;
    }
  }
  const Tensor<float> cloud = Tensor<float>::zeros({5, 3});
  EXPECT_EQ(farthest_point_sample_indices(cloud, 3), (std::vector<int64_t>{0, 0, 0}));  // all ties: index 0
  expect_error([&] { farthest_point_sample_indices(cloud, 6); }, {"k 6", "N = 5"});
  expect_error([&] { farthest_point_sample(Tensor<float>({4, 2}), 2); }, {"[N, C] with C >= 3", "[4, 2]"});
}

TEST(PointCloud, BoxCropKeepsPointsInsideInOrder) {
  const Tensor<float> cloud =
      Tensor<float>::from_vector({5, 4}, {0.f,  0.f,   0.f,  1.f,  // on the min corner
                                          0.5f, 0.5f,  0.5f, 2.f,  // inside
                                          2.f,  0.5f,  0.5f, 3.f,  // outside in x
                                          1.f,  1.f,   1.f,  4.f,  // on the max corner
                                          0.2f, -0.1f, 0.3f, 5.f});
  const Tensor<float> inc = crop_box<float>(cloud, {0.f, 0.f, 0.f}, {1.f, 1.f, 1.f});
  EXPECT_EQ(inc.shape(), (Shape{3, 4}));
  EXPECT_EQ(inc.select(1, 3).to_vector(), (std::vector<float>{1.f, 2.f, 4.f}));
  const Tensor<float> strict = crop_box<float>(cloud, {0.f, 0.f, 0.f}, {1.f, 1.f, 1.f}, BoxBounds::kStrict);
  EXPECT_EQ(strict.select(1, 3).to_vector(), (std::vector<float>{2.f}));
  EXPECT_EQ(crop_box<float>(cloud, {5.f, 5.f, 5.f}, {6.f, 6.f, 6.f}).shape(), (Shape{0, 4}));
}
