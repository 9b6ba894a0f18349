// SPDX-License-Identifier: Apache-2.0
// Strict parsing of option values: whole strings, finite numbers, exact counts.
#include <tsvdb/Exception.h>
#include <tsvdb/util/Memory.h>
#include <tsvdb/util/Parse.h>

#include <gtest/gtest.h>

using namespace tsvdb;

TEST(TestParse, NumbersAreWholeAndFinite)
{
    EXPECT_EQ(util::parseNumber("2.5", "x"), 2.5);
    EXPECT_EQ(util::parseNumber("-1e-3 ", "x"), -1e-3);
    for (const char* bad : {"", " ", "abc", "1.5x", "nan", "inf", "-inf", "1e999", "0x", "1,2"})
        EXPECT_THROW(util::parseNumber(bad, "x"), ValueError) << bad;
    EXPECT_EQ(util::parseNumbers("1,2,3", "x"), (std::vector<double>{1, 2, 3}));
    for (const char* bad : {"", ",", "1,", ",1", "1,,2", "1,nan"})
        EXPECT_THROW(util::parseNumbers(bad, "x"), ValueError) << bad;
    try {
        util::parseNumbers("1,b", "--flag");
        FAIL();
    } catch (const ValueError& e) {
        EXPECT_NE(std::string(e.what()).find("--flag"), std::string::npos);
    }
}

TEST(TestParse, TriplesTakeOneOrExactlyThreeNumbers)
{
    EXPECT_EQ(util::parseTriple("0.5", "x"), (std::array<double, 3>{0.5, 0.5, 0.5}));
    EXPECT_EQ(util::parseTriple("1,2,3", "x"), (std::array<double, 3>{1, 2, 3}));
    for (const char* bad : {"1,2", "1,2,3,4", "", "1,2,", "a,b,c"})
        EXPECT_THROW(util::parseTriple(bad, "x"), ValueError) << bad;
}

TEST(TestParse, ColoursAreNonNegativeTriples)
{
    const auto c = util::parseColours("1,0,0;0,0.5,1", "--palette");
    ASSERT_EQ(c.size(), 2u);
    EXPECT_EQ(c[1], (std::array<double, 3>{0, 0.5, 1}));
    for (const char* bad : {"", ";", "1,0,0;", "1,0", "1,0,0;0,0", "-1,0,0", "1,0,0;;0,0,1", "1,0,nan"})
        EXPECT_THROW(util::parseColours(bad, "--palette"), ValueError) << bad;
}

TEST(TestParse, MemorySizesAndBudgets)
{
    EXPECT_EQ(util::parseMemorySize("4G", "m"), uint64_t(4) << 30);
    EXPECT_EQ(util::parseMemorySize("512M", "m"), uint64_t(512) << 20);
    EXPECT_EQ(util::parseMemorySize("1.5GiB", "m"), uint64_t(3) << 29);
    EXPECT_EQ(util::parseMemorySize("800k", "m"), uint64_t(800) << 10);
    EXPECT_EQ(util::parseMemorySize("2TB", "m"), uint64_t(2) << 40);
    EXPECT_EQ(util::parseMemorySize("4096", "m"), 4096u);
    for (const char* bad : {"", "G", "0", "-1G", "10X", "nanG", "1e30T", "4GG"})
        EXPECT_THROW(util::parseMemorySize(bad, "--max-memory"), ValueError) << bad;
    EXPECT_EQ(util::formatBytes(512), "512 bytes");
    EXPECT_EQ(util::formatBytes(uint64_t(3) << 29), "1.5 GB");
    EXPECT_NO_THROW(util::checkMemory(10, 20, 30, "w", "h"));
    EXPECT_NO_THROW(util::checkMemory(uint64_t(1) << 40, 0, 0, "w", "h")); // no limit
    try {
        util::checkMemory(uint64_t(2) << 30, uint64_t(1) << 30, uint64_t(2) << 30, "the solve", "lower it");
        FAIL();
    } catch (const ResourceError& e) {
        EXPECT_EQ(std::string(e.what()), "the solve needs about 2 GB more (1 GB in use), over the memory limit of 2 GB: lower it");
    }
    // what this process holds and what the system could still give: known on Linux
    EXPECT_GT(util::residentBytes(), 0u);
    EXPECT_GT(util::availableMemoryBytes(), 0u);
}
